#!/usr/bin/env bash
# Install Debian packages that the tests use, only those missing: .ci/apt-install.sh PKG...
# Where they cannot be installed (no apt-get, not root, no network) it says so and exits 0:
# the tests that need them skip with a loud reason instead of failing the whole run.
set -u
missing=()
for pkg in "$@"; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
[ ${#missing[@]} -eq 0 ] && exit 0

warn() { echo "WARNING: cannot install ${missing[*]} ($1); the tests that need them will be skipped" >&2; exit 0; }
command -v apt-get >/dev/null || warn "no apt-get on this machine"
sudo=""
if [ "$(id -u)" -ne 0 ]; then
    command -v sudo >/dev/null && sudo -n true 2>/dev/null || warn "not root and no password-less sudo"
    sudo="sudo -n"
fi
echo "installing ${missing[*]} with apt-get" >&2
export DEBIAN_FRONTEND=noninteractive
$sudo apt-get update -qq || warn "apt-get update failed"
$sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null || warn "apt-get install failed"
