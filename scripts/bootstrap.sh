#!/usr/bin/env bash
# Set up everything isomitsuba needs, idempotently; a no-op run takes well under a second.
#
#   1. system packages (apt): libllvm19 (Dr.Jit 1.5's LLVM backend needs libLLVM >= 17),
#      libvolpack1-dev (ships the BrainSmall CT data set), chromium + chromium-driver
#      (the headless browser of the viewer's tests), and mricron-data (real NIfTI files:
#      the MNI ch2 template and the AAL atlas, read by the tests of suggested iso-values),
#      libllvm15 (bookworm's default, too old for Dr.Jit: tests/test_preflight.py
#      checks that it is refused with the fix, not loaded), and gcc + libc6-dev (they
#      build isomitsuba/embree_isa.c, the AVX2 proxy's cap on Embree: isomitsuba/isa.py);
#   2. .venv/ with the project installed editable, with its dev and viewer extras;
#   3. data/brainsmall.den, copied from libvolpack1-dev's examples (or its .deb);
#   4. a report of the libLLVM Dr.Jit will load (isomitsuba/preflight.py).
#
# Environment: PYTHON (interpreter for the venv, default python3),
#              BOOTSTRAP_FORCE=1 (redo the pip step even if the stamp says it is current).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"

PYTHON="${PYTHON:-python3}"
VENV="$ROOT/.venv"
STAMP="$VENV/.isomitsuba-bootstrap"
APT_PACKAGES=(libllvm19 libvolpack1-dev chromium chromium-driver mricron-data libllvm15
              gcc libc6-dev)
DEN_NAME="brainsmall.den"
DEN_DOC_DIR="/usr/share/doc/libvolpack1-dev/examples"
DEN_DEST="$ROOT/data/$DEN_NAME"

say() { printf 'bootstrap: %s\n' "$*"; }
warn() { printf 'bootstrap: WARNING: %s\n' "$*" >&2; }
die() { printf 'bootstrap: ERROR: %s\n' "$*" >&2; exit 1; }

# Run a command as root: directly, through sudo, or not at all (returns 1)
as_root() {
    if [ "$(id -u)" -eq 0 ]; then
        "$@"
    elif command -v sudo >/dev/null 2>&1; then
        sudo "$@"
    else
        return 1
    fi
}
can_be_root() { [ "$(id -u)" -eq 0 ] || command -v sudo >/dev/null 2>&1; }

apt_updated=0
apt_update_once() {
    if [ "$apt_updated" -eq 0 ]; then
        say "apt-get update"
        as_root env DEBIAN_FRONTEND=noninteractive apt-get update -qq
        apt_updated=1
    fi
}

# ------------- System packages -------------
is_installed() {
    [ "$(dpkg-query -W -f='${db:Status-Status}' "$1" 2>/dev/null || true)" = "installed" ]
}

missing=()
if command -v dpkg-query >/dev/null 2>&1; then
    for pkg in "${APT_PACKAGES[@]}"; do
        is_installed "$pkg" || missing+=("$pkg")
    done
fi

if ! command -v apt-get >/dev/null 2>&1 || ! command -v dpkg-query >/dev/null 2>&1; then
    warn "apt-get/dpkg not available; install by hand: a libLLVM >= 17 shared library" \
         "(e.g. LLVM 19; point DRJIT_LIBLLVM_PATH at it if it is not in /usr/lib)" \
         "and the BrainSmall data set (brainsmall.den from VolPack's examples) as $DEN_DEST"
elif [ "${#missing[@]}" -eq 0 ]; then
    say "apt: ${APT_PACKAGES[*]} already installed"
elif can_be_root; then
    say "apt: installing ${missing[*]}"
    apt_update_once
    as_root env DEBIAN_FRONTEND=noninteractive \
        apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
else
    warn "not root and no sudo; install by hand:" \
         "apt-get install --no-install-recommends ${missing[*]}"
fi

# ------------- Virtual environment -------------
if [ -x "$VENV/bin/python" ] && ! "$VENV/bin/python" -c '' >/dev/null 2>&1; then
    warn "$VENV/bin/python does not run (moved or interpreter removed); recreating .venv"
    rm -rf "$VENV"
fi
if [ ! -x "$VENV/bin/python" ]; then
    say "creating .venv with $PYTHON ($("$PYTHON" --version 2>&1))"
    "$PYTHON" -m venv "$VENV" || die "'$PYTHON -m venv' failed (Debian: apt-get install python3-venv)"
else
    say ".venv exists ($("$VENV/bin/python" --version 2>&1))"
fi

# The stamp is keyed on pyproject.toml, the interpreter and the repository path;
# besides, the pinned versions must really be the installed ones.
want_stamp="$( { cat pyproject.toml; "$VENV/bin/python" -VV; echo "$ROOT"; } | sha256sum | cut -d' ' -f1)"
pins="$(grep -oE '"(mitsuba|drjit)==[^"]+"' pyproject.toml | tr -d '"' | tr '\n' ' ')"
pins_ok() {
    "$VENV/bin/python" - "$@" <<'EOF' >/dev/null 2>&1
import sys
from importlib.metadata import version, PackageNotFoundError
try:
    ok = all(version(n) == v for n, v in (p.split("==") for p in sys.argv[1:]))
    ok = ok and version("isomitsuba") is not None
except PackageNotFoundError:
    ok = False
sys.exit(0 if ok else 1)
EOF
}
# shellcheck disable=SC2086
if [ "${BOOTSTRAP_FORCE:-0}" != 1 ] && [ -f "$STAMP" ] \
        && [ "$(cat "$STAMP")" = "$want_stamp" ] && pins_ok $pins; then
    say "pip: up to date (${pins% }, isomitsuba editable)"
else
    say "pip: installing -e '.[dev,viewer]' (${pins% })"
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check -e '.[dev,viewer]'
    # shellcheck disable=SC2086
    pins_ok $pins || die "after pip install, the installed versions do not match: ${pins% }"
    echo "$want_stamp" > "$STAMP"
    say "pip: done"
fi

# ------------- BrainSmall data set -------------
find_den_in() {  # print the first brainsmall.den(.gz) under $1
    { find "$1" \( -name "$DEN_NAME" -o -name "$DEN_NAME.gz" \) -print 2>/dev/null || true; } \
        | head -n 1
}
copy_den() {  # copy (gunzipping if needed) $1 to $DEN_DEST, atomically
    mkdir -p "$(dirname "$DEN_DEST")"
    case "$1" in
        *.gz) gzip -dc "$1" > "$DEN_DEST.tmp" ;;
        *)    cp "$1" "$DEN_DEST.tmp" ;;
    esac
    mv "$DEN_DEST.tmp" "$DEN_DEST"
}

doc_den="$(find_den_in "$DEN_DOC_DIR" 2>/dev/null || true)"
if [ -s "$DEN_DEST" ] && { [ -z "$doc_den" ] || [ "${doc_den%.gz}" != "$doc_den" ] \
        || cmp -s "$doc_den" "$DEN_DEST"; }; then
    say "data: $DEN_DEST present ($(wc -c < "$DEN_DEST") bytes)"
elif [ -n "$doc_den" ]; then
    copy_den "$doc_den"
    say "data: copied $doc_den -> $DEN_DEST"
elif command -v apt-get >/dev/null 2>&1 && command -v dpkg >/dev/null 2>&1; then
    # Minimal images drop /usr/share/doc/* on install: take it from the .deb itself
    tmp="$(mktemp -d)"
    trap 'rm -rf "$tmp"' EXIT
    say "data: $DEN_DOC_DIR/$DEN_NAME absent; extracting it from libvolpack1-dev's .deb"
    if ! (cd "$tmp" && apt-get download -qq libvolpack1-dev >/dev/null 2>&1); then
        can_be_root && apt_update_once
        (cd "$tmp" && apt-get download -qq libvolpack1-dev >/dev/null) \
            || die "apt-get download libvolpack1-dev failed; put $DEN_NAME at $DEN_DEST by hand"
    fi
    dpkg -x "$tmp"/libvolpack1-dev_*.deb "$tmp/root"
    deb_den="$(find_den_in "$tmp/root")"
    [ -n "$deb_den" ] || die "no $DEN_NAME inside libvolpack1-dev's .deb"
    copy_den "$deb_den"
    say "data: extracted ${deb_den#"$tmp/root"} from the .deb -> $DEN_DEST"
else
    warn "no $DEN_NAME found and no apt-get to fetch it; put it at $DEN_DEST by hand"
fi

# ------------- libLLVM seen by Dr.Jit -------------
# Run from its file, so that the package __init__ (which may import mitsuba) stays out
# of it, and without putting isomitsuba/ on sys.path (its modules could shadow stdlib ones)
if ! "$VENV/bin/python" -c 'import runpy, sys; runpy.run_path(sys.argv[1], run_name="__main__")' \
        isomitsuba/preflight.py | sed 's/^/bootstrap: /'; then
    warn "llvm_* variants will be refused (see above); scalar_* and cuda_* still work"
fi
say "ready"
