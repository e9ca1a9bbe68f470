#!/usr/bin/env bash
# Set everything up on a fresh Debian machine and run one job:
#   bash tools/quickstart.sh demo    # the embedded default demo
#   bash tools/quickstart.sh test    # lint, type check and the whole test suite
# Needs only python3 (>= 3.11) and the package registries. As root it installs the system
# packages for headless OpenGL (Mesa EGL), a virtual display and systemd-analyze.
set -euo pipefail
cd "$(dirname "$0")/.."
job="${1:-}"
case "$job" in
  demo|test) shift ;;
  *) echo "usage: bash tools/quickstart.sh demo|test [args...]" >&2; exit 2 ;;
esac

apt_packages=(libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri libglx-mesa0 xvfb xauth systemd)
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  missing=()
  for p in "${apt_packages[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    echo "quickstart: installing system packages: ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  fi
elif [ "$(id -u)" != 0 ]; then
  echo "quickstart: not root, so not installing system packages (${apt_packages[*]})." >&2
  echo "quickstart: OpenGL tests need Mesa's EGL; install those packages if they are missing." >&2
fi

py="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  echo "quickstart: creating .venv"
  "$py" -m venv .venv
fi
stamp=.venv/.livemocap-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  echo "quickstart: installing livemocap and its test tools into .venv"
  .venv/bin/python -m pip install -q --upgrade pip
  .venv/bin/python -m pip install -q -e ".[test]"
  touch "$stamp"
fi

# An editable install leaves our own modules uncompiled, and with PYTHONDONTWRITEBYTECODE set
# every process would compile them again at start (a few tenths of a second per process, which
# the tests and a restarted daemon process pay each time). Compile them once; Python reuses the
# cache until a source file changes.
.venv/bin/python -m compileall -q src >/dev/null

if [ "$job" = demo ]; then
  exec .venv/bin/livemocap demo "$@"
fi

echo "quickstart: ruff"
.venv/bin/ruff check src tests tools
.venv/bin/ruff format --check src tests tools
echo "quickstart: mypy (strict on src/)"
.venv/bin/mypy
echo "quickstart: pytest"
exec .venv/bin/python -m pytest "$@"
