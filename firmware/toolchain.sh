#!/bin/sh
# `make toolchain`: install what the firmware needs (avr-gcc, avr-libc, the Arduino AVR core,
# simavr and its library, a host C compiler for the harness) when any of it is missing.
# As root with apt-get (CI: a fresh Debian, no stdin) it installs; otherwise it says what is
# missing and exits 0, and the firmware tests skip with the same message.
set -u
PKGS="gcc-avr avr-libc arduino-core-avr simavr libsimavr-dev libsimavrparts1"
missing=""
command -v avr-gcc >/dev/null 2>&1 || missing="$missing gcc-avr"
[ -f /usr/lib/avr/include/avr/io.h ] || missing="$missing avr-libc"
[ -f /usr/share/arduino/hardware/arduino/avr/cores/arduino/Arduino.h ] || missing="$missing arduino-core-avr"
[ -f /usr/include/simavr/sim_avr.h ] || missing="$missing libsimavr-dev"
host_cc=""
command -v cc >/dev/null 2>&1 || host_cc="gcc libc6-dev"
missing="$missing${host_cc:+ $host_cc}"
[ -z "$missing" ] && exit 0

if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "firmware toolchain: installing$missing"
    export DEBIAN_FRONTEND=noninteractive
    if apt-get update -qq </dev/null &&
       apt-get install -y -qq --no-install-recommends $PKGS $host_cc </dev/null >/dev/null; then
        echo "firmware toolchain: installed"
    else
        echo "firmware toolchain: apt-get failed; the firmware tests will be skipped"
    fi
else
    echo "firmware toolchain missing:$missing (install them, or run 'make toolchain' as root);" \
         "the firmware tests will be skipped"
fi
exit 0
