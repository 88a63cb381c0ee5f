"""The tests that touch precision, machines and bases, run again as on a CPU with native bf16
(`PPSMM_NATIVE_BF16=1`): no test may assume the CPU it runs on (the default run covers the other float path; the
whole suite on this one is `PPSMM_NATIVE_BF16=1 .venv/bin/python -m pytest -q`)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import PHONE_DEMOS_ENV, TINY_BASE_ENV

ROOT = Path(__file__).resolve().parents[1]
# tests/test_precision.py is not among them: each of its tests already runs as on both kinds of CPU (its `native`
# fixture sets PPSMM_NATIVE_BF16 itself), so a forced rerun would repeat them exactly.
MODULES = ("tests/test_machine.py", "tests/test_bases.py", "tests/test_evaluation.py")
# Run once, in the default pass, only: a killed evaluation's resume and subprocess environments step the same fp32
# policy on either kind of CPU (13 s of this test's 39).
NOT_AGAIN = "not sigkill and not subprocess_environments"


@pytest.mark.parametrize("native", ["1"])
def test_the_precision_and_machine_tests_pass_as_on_a_cpu_with_native_bf16(native, tiny_base, phone_demos, tmp_path):
    # The tiny base and the demos are this run's (pretraining and collection compute the same on either kind of
    # CPU): this test took 26 s rebuilding them in the fresh interpreter, 16.5 s without.
    env = {**os.environ, "PPSMM_NATIVE_BF16": native, "OPENBLAS_NUM_THREADS": "1", TINY_BASE_ENV: str(tiny_base),
           PHONE_DEMOS_ENV: str(phone_demos)}
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "not slow",
                           "-k", NOT_AGAIN, "--basetemp", str(tmp_path / "t"), *MODULES], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    assert " passed" in done.stdout.splitlines()[-1]
