#!/usr/bin/env bash
# Make sure an LLVM new enough for Dr.Jit's llvm back-end is present: Mitsuba's
# llvm_ad_* variants abort on Debian 12's LLVM 15 ("LLVM ERROR: Cannot select:
# ... fminimum"). Installs Debian's libllvm19 when it is missing and we are root;
# prints the path of the library found (for DRJIT_LIBLLVM_PATH).
set -euo pipefail
find_llvm() {
    ls /usr/lib/*/libLLVM-{16,17,18,19,2?}.so /usr/lib/*/libLLVM.so.{16,17,18,19,2?}* \
       /usr/lib/llvm-{16,17,18,19,2?}/lib/libLLVM*.so 2>/dev/null | head -n 1
}
lib=$(find_llvm || true)
if [ -z "$lib" ]; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
        echo "ensure_llvm: installing libllvm19 (Mitsuba's llvm variants need LLVM >= 16)" >&2
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -qq >/dev/null
        apt-get install -y -qq libllvm19 >/dev/null
        lib=$(find_llvm || true)
    fi
fi
if [ -z "$lib" ]; then
    echo "ensure_llvm: no LLVM >= 16 found and cannot install one (not root?). Run" >&2
    echo "    sudo apt-get install -y libllvm19" >&2
    echo "or point DRJIT_LIBLLVM_PATH at a libLLVM >= 16." >&2
    exit 1
fi
echo "$lib"
