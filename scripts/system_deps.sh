#!/usr/bin/env bash
# System libraries that pip cannot install, installed only where missing (sourced by scripts/up.sh and test.sh):
# - an offscreen OpenGL for `adp play` / `adp eval push --video` (MuJoCo's renderer through EGL or OSMesa): any
#   libEGL or libOSMesa already present is used; otherwise libosmesa6 (Mesa's software OSMesa: one package, no
#   display, no GPU, no vendor dispatch to configure);
# - with --test, the Prometheus server binary, which tests/test_dashboards.py runs against a live stack.
# It installs with apt-get only as root (or with passwordless sudo); otherwise it says what to install and goes on.
set -uo pipefail

want_test=0
[ "${1:-}" = "--test" ] && want_test=1

have_lib() { ldconfig -p 2>/dev/null | grep -q "lib$1\.so"; }

apt_install() {
    local sudo=""
    if [ "$(id -u)" -ne 0 ]; then
        if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then sudo="sudo -n"; else
            echo "system_deps: not root: install these yourself: apt-get install -y $*" >&2; return 1; fi
    fi
    if ! command -v apt-get >/dev/null 2>&1; then
        echo "system_deps: no apt-get here: install the equivalent of Debian's $* with your package manager" >&2
        return 1
    fi
    echo "system_deps: apt-get install $*"
    if [ ! -f /tmp/.adp-apt-updated ]; then
        $sudo apt-get update -qq && touch /tmp/.adp-apt-updated
    fi
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "$@" >/dev/null
}

# EGL counts only with a vendor implementation behind glvnd's libEGL (Mesa's or NVIDIA's), as services/play/gl.py
if { have_lib EGL && { have_lib EGL_mesa || have_lib EGL_nvidia; }; } || have_lib OSMesa; then
    :
else
    apt_install libosmesa6 || echo "system_deps: rendering (adp play, its tests) needs libEGL or libOSMesa" >&2
fi

if [ "$want_test" -eq 1 ] && ! command -v prometheus >/dev/null 2>&1; then
    apt_install prometheus || echo "system_deps: tests/test_dashboards.py needs the prometheus binary" >&2
    # Debian's package starts a system service on :9090; the tests run their own server on a free port
    if command -v systemctl >/dev/null 2>&1; then systemctl disable --now prometheus >/dev/null 2>&1 || true; fi
fi
exit 0
