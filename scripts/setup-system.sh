#!/bin/sh
# System packages for the tests that need more than Python: the AVR toolchain and simavr (the firmware
# tests, tests/test_firmware.py) and Debian's chromium (the browser tests of `hmt view` and the drive
# loop's monitor, tests/test_view.py and tests/test_monitor.py, through Playwright). `make setup` runs
# this. As root (CI, a container) it installs what is missing with apt-get; otherwise it prints one line
# saying what to install and succeeds (those tests then skip with the same line).
PKGS="gcc-avr avr-libc simavr libsimavr-dev"
missing=""
command -v avr-gcc >/dev/null 2>&1 || missing="$missing gcc-avr"
[ -f /usr/lib/avr/include/avr/io.h ] || missing="$missing avr-libc"
command -v simavr >/dev/null 2>&1 || missing="$missing simavr"
[ -f /usr/include/simavr/sim_avr.h ] || missing="$missing libsimavr-dev"
[ -x /usr/bin/chromium ] || { missing="$missing chromium"; PKGS="$PKGS chromium"; }
[ -z "$missing" ] && exit 0
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "setup: installing:$missing"
    if DEBIAN_FRONTEND=noninteractive apt-get install -y -q $PKGS >/dev/null 2>&1 || \
       { apt-get update -q >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -q $PKGS >/dev/null 2>&1; }; then
        exit 0
    fi
    echo "setup: apt-get could not install$missing; the tests that need them will skip (apt-get install $PKGS)"
    exit 0
fi
echo "setup: the firmware / browser tests will skip:$missing missing (as root: apt-get install $PKGS)"
exit 0
