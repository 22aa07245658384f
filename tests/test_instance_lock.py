"""The SITL harnesses' instance reservation (tests/instance_lock.py) across processes."""

from __future__ import annotations

import glob
import os
import subprocess
import sys

import pytest

from tests.instance_lock import LOCK_DIR, claim_instance

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _claim_in_another_process(kind: str) -> int:
    code = ("from tests.instance_lock import claim_instance; "
            f"print(claim_instance({kind!r}, range(3, 6), lambda n: True)[0])")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=30, check=True)
    return int(out.stdout)


@pytest.fixture
def kind():
    """A lock kind of this test's own; its lock files removed after."""
    name = f"lock-test-{os.getpid()}"
    yield name
    for path in glob.glob(os.path.join(LOCK_DIR, f"aneso-{name}-*.lock")):
        os.remove(path)


def test_an_instance_held_by_one_process_is_not_given_to_another(kind):
    n, lock = claim_instance(kind, range(3, 6), lambda n: True)
    try:
        assert n == 3
        assert _claim_in_another_process(kind) == 4
    finally:
        lock.close()
    # released with its file: the next process gets it back
    assert _claim_in_another_process(kind) == 3


def test_an_instance_whose_ports_are_busy_is_skipped(kind):
    n, lock = claim_instance(kind, range(3, 6), lambda n: n != 3)
    lock.close()
    assert n == 4
