#!/usr/bin/env bash
# Prints the path of a Python 3.12 interpreter (lerobot 0.6.1 needs >= 3.12).
# Order: $PYTHON, pyenv's 3.12.x, python3.12 on PATH, python3 if it is 3.12.
set -u
is312() { "$1" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 12) else 1)' >/dev/null 2>&1; }
cands=()
[ -n "${PYTHON:-}" ] && cands+=("$PYTHON")
if command -v pyenv >/dev/null 2>&1; then
  for v in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.12(\.|$)' | sort -V -r); do
    cands+=("$(pyenv root)/versions/$v/bin/python3.12")
  done
fi
for d in "$HOME"/.pyenv/versions/3.12*/bin/python3.12 /usr/bin/python3.12 /usr/local/bin/python3.12; do
  cands+=("$d")
done
command -v python3.12 >/dev/null 2>&1 && cands+=("$(command -v python3.12)")
command -v python3 >/dev/null 2>&1 && cands+=("$(command -v python3)")
for c in "${cands[@]}"; do
  if [ -x "$c" ] && PYENV_VERSION=3.12 is312 "$c"; then
    echo "$c"
    exit 0
  fi
done
echo "no Python 3.12 found: install it (e.g. pyenv install 3.12) or set PYTHON=/path/to/python3.12" >&2
exit 1
