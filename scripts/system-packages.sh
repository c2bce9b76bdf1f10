#!/usr/bin/env bash
# The system packages s2r-sysid needs beyond Python: Debian's libosmesa6 (offscreen video,
# s2r-sysid render), gcc-avr, avr-libc, simavr and g++ (the firmware, firmware/), and
# libsimavr-dev with libsimavrparts1 (the firmware-in-the-loop harness, firmware/hil/).
# As root with apt-get they are installed; otherwise this says which to install. Called by
# scripts/setup.sh (make setup, make test, make example) and by .ci/run. Idempotent.
set -euo pipefail
# offscreen rendering (s2r-sysid render, the video of make example): OSMesa, Debian's libosmesa6.
# As root it is installed with apt-get; otherwise say how (EGL, MUJOCO_GL=egl, may work without it).
if ! ldconfig -p 2>/dev/null | grep -q 'libOSMesa\.so'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get > /dev/null; then
    echo "installing libosmesa6 (offscreen rendering) with apt-get"
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y -qq libosmesa6 > /dev/null 2>&1 \
      || { apt-get update -qq > /dev/null && apt-get install -y -qq libosmesa6 > /dev/null; } \
      || echo "warning: apt-get could not install libosmesa6; s2r-sysid render will try EGL" >&2
  else
    echo "note: s2r-sysid render needs libosmesa6 (sudo apt-get install libosmesa6) or EGL (MUJOCO_GL=egl)" >&2
  fi
fi
# the Arduino firmware (firmware/, tests/test_firmware.py): avr-gcc with avr-libc, simavr, g++.
# As root it is installed with apt-get; otherwise say how (the firmware tests skip without them).
if ! command -v avr-gcc > /dev/null || ! command -v simavr > /dev/null || ! command -v g++ > /dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get > /dev/null; then
    echo "installing gcc-avr avr-libc simavr g++ (the firmware build and its simavr test) with apt-get"
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y -qq gcc-avr avr-libc simavr g++ > /dev/null 2>&1 \
      || { apt-get update -qq > /dev/null && apt-get install -y -qq gcc-avr avr-libc simavr g++ > /dev/null; } \
      || echo "warning: apt-get could not install gcc-avr avr-libc simavr; the firmware tests will skip (fail under S2R_REQUIRE_AVR=1)" >&2
  else
    echo "note: the firmware tests need gcc-avr avr-libc simavr g++ (sudo apt-get install gcc-avr avr-libc simavr g++)" >&2
  fi
fi
# the firmware in the loop (firmware/hil/, tests/test_firmware_hil.py, rig serve --firmware):
# the simavr library and headers (libsimavr-dev, libsimavrparts1) and a C compiler.
if [ ! -e /usr/include/simavr/sim_avr.h ] || ! command -v cc > /dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get > /dev/null; then
    echo "installing libsimavr-dev libsimavrparts1 gcc (the firmware-in-the-loop harness) with apt-get"
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y -qq libsimavr-dev libsimavrparts1 gcc > /dev/null 2>&1 \
      || { apt-get update -qq > /dev/null && apt-get install -y -qq libsimavr-dev libsimavrparts1 gcc > /dev/null; } \
      || echo "warning: apt-get could not install libsimavr-dev libsimavrparts1; the firmware-in-the-loop tests will skip (fail under S2R_REQUIRE_AVR=1)" >&2
  else
    echo "note: the firmware-in-the-loop tests need libsimavr-dev libsimavrparts1 gcc (sudo apt-get install libsimavr-dev libsimavrparts1 gcc)" >&2
  fi
fi
