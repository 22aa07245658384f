"""Does every dependency of the companion install have a binary wheel for a Raspberry Pi?

Reads ``[project] dependencies`` from ``pyproject.toml`` (what ``pip install
aneso-offboard`` pulls: the companion's lean install, no extras) and asks pip to download
binary wheels only, for 64-bit Raspberry Pi OS (aarch64, glibc 2.36 on Bookworm: the
manylinux tags up to 2_28) and each Python version given (Bookworm ships 3.11). A
dependency without a wheel there would be built from source on the Pi (minutes, a
compiler, or a failure): that is what this finds. Needs the package registry.

    python tools/check_pi_wheels.py [--python 3.11 --python 3.13] [--dest DIR]

Prints one line per version with the wheels found, exit 0 when all resolved, 1 when pip
could not find a wheel for something (its message names what).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PLATFORMS = ("manylinux_2_28_aarch64", "manylinux_2_17_aarch64", "manylinux2014_aarch64")


def dependencies(pyproject: Path = ROOT / "pyproject.toml") -> list[str]:
    with open(pyproject, "rb") as f:
        return list(tomllib.load(f)["project"]["dependencies"])


def check(python: str, dest: Path) -> tuple[bool, str]:
    cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--disable-pip-version-check",
           "--only-binary=:all:", "--implementation", "cp", "--python-version", python,
           "-d", str(dest)]
    for platform in PLATFORMS:
        cmd += ["--platform", platform]
    done = subprocess.run(cmd + dependencies(), capture_output=True, text=True)
    if done.returncode != 0:
        errors = [line for line in done.stderr.splitlines() if line.startswith("ERROR")]
        return False, "; ".join(errors) or done.stderr.strip()[-500:]
    return True, ", ".join(sorted(p.name for p in dest.glob("*.whl")))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--python", action="append", metavar="X.Y",
                    help="Python version of the Pi (repeat; default 3.11, Bookworm's)")
    ap.add_argument("--dest", metavar="DIR", help="keep the wheels here (default: a "
                    "temporary directory)")
    args = ap.parse_args(argv)
    ok = True
    for python in args.python or ["3.11"]:
        with tempfile.TemporaryDirectory() as tmp:
            dest = Path(args.dest) / python if args.dest else Path(tmp)
            found, what = check(python, dest)
            ok &= found
            print(f"aarch64 cp{python.replace('.', '')}: {'ok' if found else 'MISSING'}: "
                  f"{what}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
