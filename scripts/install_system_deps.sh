#!/usr/bin/env bash
# Optional native speed-ups. CHOLMOD (scikit-sparse) needs SuiteSparse headers and an
# optimised BLAS from Debian; without root (or without apt) rbadv falls back to the
# wheel-only backends (cholespy, then scipy's splu) and says so once.
set -u
PY=${1:-.venv/bin/python}
if "$PY" -c "import sksparse.cholmod" 2>/dev/null; then exit 0; fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
  if ! dpkg -s libsuitesparse-dev libopenblas0-pthread >/dev/null 2>&1; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libsuitesparse-dev libopenblas0-pthread) >/dev/null 2>&1 \
      || echo "rbadv: could not apt-get install libsuitesparse-dev/libopenblas0-pthread; using cholespy/scipy instead of CHOLMOD" >&2
  fi
  if dpkg -s libsuitesparse-dev >/dev/null 2>&1; then
    "$PY" -m pip install -q scikit-sparse==0.4.16 >/dev/null 2>&1 \
      || echo "rbadv: scikit-sparse==0.4.16 did not build; using cholespy/scipy instead of CHOLMOD" >&2
  fi
else
  echo "rbadv: not root, skipping CHOLMOD (scikit-sparse); using cholespy/scipy" >&2
fi
exit 0
