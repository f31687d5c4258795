#!/usr/bin/env bash
# Prints a Python 3.11 or 3.12 interpreter for the venv: $1 if given (checked), else the first of
# python3.11, python3.12, python3, python that is one of those versions. Else fails, saying so.
set -u
ok() {
  case "$("$1" -c 'import sys; print("%d.%d" % sys.version_info[:2])' 2>/dev/null)" in
    3.11|3.12) return 0 ;; *) return 1 ;;
  esac
}
if [ -n "${1:-}" ]; then
  ok "$1" && { echo "$1"; exit 0; }
  echo "PYTHON=$1 is not Python 3.11 or 3.12 (evojax supports those two);" \
       "pass PYTHON=/path/to/python3.11" >&2
  exit 1
fi
for p in python3.11 python3.12 python3 python; do
  command -v "$p" >/dev/null 2>&1 && ok "$p" && { echo "$p"; exit 0; }
done
echo "no Python 3.11 or 3.12 found (tried python3.11, python3.12, python3, python); evojax" \
     "supports those two: install one, or pass its path, e.g. make demo PYTHON=/usr/bin/python3.12" >&2
exit 1
