"""The softlab sketch ships in the package: `softlab firmware export DIR` writes it with its
Makefile, and avr:// without a build says exactly what to run."""

import pytest

from softlab.commands.firmware import FIRMWARE_FILES, firmware_sources
from softlab.device import avr
from softlab.errors import DeviceError

from .conftest import ROOT, assert_one_line_error


def test_export_writes_the_sketch_and_its_makefile(tmp_path, cli):
    out = tmp_path / "fw"
    res = cli("firmware", "export", out)
    assert res.code == 0, res
    for name in FIRMWARE_FILES:
        assert (out / name).read_bytes() == (ROOT / "firmware" / name).read_bytes()
    assert "make -C" in res.err
    # a folder that holds files is not overwritten without --force
    assert_one_line_error(cli("firmware", "export", out), 2, "not empty")
    assert cli("firmware", "export", out, "--force").code == 0


def test_the_sources_come_from_the_package_data():
    assert (firmware_sources() / "sperling_arm" / "sperling_arm.ino").is_file()


def test_pyproject_ships_every_exported_file():
    text = (ROOT / "pyproject.toml").read_text()
    assert '"softlab._firmware" = "firmware"' in text
    for pattern in ("Makefile", "README.md", "toolchain.sh", "harness/*.c",
                    "sperling_arm/*.ino"):
        assert f'"{pattern}"' in text


@pytest.mark.parametrize("in_checkout, words", [
    (True, "run `make firmware` in the checkout"),
    (False, "softlab firmware export DIR && make -C DIR"),
])
def test_avr_without_a_build_says_what_to_run(tmp_path, monkeypatch, in_checkout, words):
    monkeypatch.setattr(avr, "BUILD_DIR", tmp_path / "nothing")
    monkeypatch.setattr(avr, "IN_CHECKOUT", in_checkout)
    monkeypatch.delenv("SOFTLAB_FIRMWARE_BUILD", raising=False)
    with pytest.raises(DeviceError, match="not built") as info:
        avr.built_files("sperling-arm")
    assert words in str(info.value)
    assert "SOFTLAB_FIRMWARE_BUILD" in str(info.value) or in_checkout
