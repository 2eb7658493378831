"""The board firmware (Arduino sketch, emulator harness, Makefile), shipped as softlab._firmware:
``softlab firmware export DIR`` writes it out to build and flash."""
