"""``softlab firmware export DIR``: the board's sketch and its Makefile, out of the package."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

firmware_app = typer.Typer(help="The board firmware (Arduino sketch) shipped with softlab.",
                           no_args_is_help=True)

#: What is exported: the sources, never a build.
FIRMWARE_FILES = ("Makefile", "README.md", "toolchain.sh", "harness/avr_harness.c",
                  "sperling_arm/sperling_arm.ino")


def firmware_sources() -> Path:
    """Where the shipped firmware lives: softlab._firmware (a wheel or an editable install),
    else the checkout's firmware/."""
    try:
        from softlab.rigs import package_dir

        found = package_dir("softlab._firmware")
        if (found / "Makefile").is_file():
            return found
    except (ModuleNotFoundError, TypeError):
        pass
    from softlab.device.avr import CHECKOUT_FIRMWARE

    return CHECKOUT_FIRMWARE


def export(folder: Path, force: bool = False) -> list[Path]:
    """Copy the firmware's sources into ``folder`` (refused if it holds files, unless force)."""
    import shutil

    from softlab.errors import SoftlabError
    from softlab.store import check_output_dir

    src = firmware_sources()
    missing = [f for f in FIRMWARE_FILES if not (src / f).is_file()]
    if missing:
        raise SoftlabError(f"this softlab install lacks its firmware ({', '.join(missing)} "
                           f"in {src}): reinstall softlab")
    check_output_dir(folder, force).mkdir(parents=True, exist_ok=True)
    out = []
    for name in FIRMWARE_FILES:
        target = folder / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src / name, target)
        out.append(target)
    (folder / "toolchain.sh").chmod(0o755)
    return out


@firmware_app.command("export")
def export_command(
    folder: Annotated[Path, typer.Argument(help="Folder to write the sketch and Makefile to.")],
    force: Annotated[bool, typer.Option("--force", help="Write into a folder that holds "
                                        "files (they are overwritten).")] = False,
) -> None:
    """Write the softlab sketch (sperling_arm.ino), the emulator harness and their Makefile.

    Then `make -C DIR` builds the firmware and the emulator (avr-gcc, Debian's Arduino core,
    libsimavr; `sh DIR/toolchain.sh` says what is missing), `make -C DIR flash PORT=...` uploads
    it, and SOFTLAB_FIRMWARE_BUILD=DIR/build lets `--device avr://sperling-arm` run it.
    """
    from softlab.commands.ui import err

    files = export(folder, force)
    for f in files:
        print(f)
    err.print(f"build with: make -C {folder}   (then SOFTLAB_FIRMWARE_BUILD={folder}/build "
              "for avr://)", soft_wrap=True)


def register(app: typer.Typer) -> None:
    app.add_typer(firmware_app, name="firmware")
