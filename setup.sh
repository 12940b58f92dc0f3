#!/usr/bin/env bash
# Installs what featnet-jax needs on a fresh Debian/Ubuntu machine: the system libraries that
# open3d loads (libusb, OpenGL, OpenMP) and the Python package with its test extras. Says what
# it does step by step; pip's own output is condensed to the packages it fetches (its errors
# and warnings are shown as they come).
set -euo pipefail
cd "$(dirname "$0")"
APT_PKGS="libusb-1.0-0 libgl1 libgomp1"

echo "[1/2] system libraries that open3d loads: $APT_PKGS"
missing=""
for p in $APT_PKGS; do dpkg -s "$p" >/dev/null 2>&1 || missing="$missing $p"; done
if [ -n "$missing" ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  echo "      installing$missing (${SUDO:+sudo }apt-get install)"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $missing
else
  echo "      already present"
fi

# the distribution names of pyproject.toml's dependencies and test extras, for the step line
deps=$(python3 -c 'import re, tomllib
p = tomllib.load(open("pyproject.toml", "rb"))["project"]
reqs = p["dependencies"] + p["optional-dependencies"]["test"]
print(", ".join(dict.fromkeys(re.match(r"[\w.-]+", r).group(0) for r in reqs)))' 2>/dev/null) \
  || deps="the dependencies in pyproject.toml"
echo "[2/2] Python packages: pip install -e \".[test]\": this package and $deps"
echo "      (about 3 minutes on a fresh machine: open3d and jaxlib are the large downloads)"
start=$SECONDS
# pip's "Collecting NAME ..." / "Processing .../NAME-1.0-...whl" lines become one line of
# names, its summary a count; with pipefail the pipeline fails when pip does (awk succeeds)
PYTHONUNBUFFERED=1 python3 -m pip install --disable-pip-version-check --progress-bar off \
    -e ".[test]" |
  awk '/^(Collecting|Processing) / { if (!n++) printf "      fetching:"; name = $2
                                    sub(/.*\//, "", name); split(name, a, /[<>=!~;[(]|-[0-9]/)
                                    printf " %s", a[1]; fflush() }
       /^Requirement already satisfied/ { present++ }
       /^Successfully installed / { installed = NF - 2 }
       END { if (n) print ""
             if (installed) printf "      %d installed, %d already present\n", installed, present }'
echo "      done in $((SECONDS - start)) s; try: python3 -m experiments.register --demo"
