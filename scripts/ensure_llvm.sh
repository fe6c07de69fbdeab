#!/usr/bin/env bash
# Make sure an LLVM new enough for Dr.Jit's llvm backend (>= 16; we install 19)
# is present. Installs Debian's libllvm19 when missing and we are root.
set -euo pipefail
have() { ls /usr/lib/x86_64-linux-gnu/libLLVM-1[6-9]*.so* /usr/lib/*/libLLVM.so.1[6-9]* /usr/lib/llvm-1[6-9]/lib/libLLVM*.so* >/dev/null 2>&1; }
if have; then exit 0; fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    echo "ensure_llvm: installing libllvm19 (Mitsuba's llvm variants need LLVM >= 16)"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq >/dev/null
    apt-get install -y -qq libllvm19 >/dev/null
else
    echo "ensure_llvm: libllvm19 is missing and I am not root; install it with" >&2
    echo "    sudo apt-get install -y libllvm19" >&2
    echo "and/or set DRJIT_LIBLLVM_PATH to a libLLVM >= 16." >&2
    exit 1
fi
