"""The bench's ledger: a stage with a recorded key is not rerun, a changed key reruns it, and two workers on one
directory never run the same stage at once."""
from __future__ import annotations

import threading
from pathlib import Path

from ppsmm.bench.ledger import Ledger


def test_a_recorded_stage_is_returned_and_a_changed_key_reruns_it(tmp_path: Path):
    ledger, calls, stale = Ledger(tmp_path), [], []
    work = lambda: calls.append(1) or {"n": len(calls)}  # noqa: E731
    assert ledger.run("eval/phone/pps", "k1", work) == {"n": 1}
    assert ledger.run("eval/phone/pps", "k1", work) == {"n": 1} and len(calls) == 1
    assert ledger.run("eval/phone/pps", "k2", work, on_stale=lambda: stale.append(1)) == {"n": 2}
    assert stale == [1] and ledger.get("eval/phone/pps", "k1") is None
    assert ledger.records()["eval/phone/pps"]["key"] == "k2"
    assert not list(ledger.dir.glob("*.lock"))  # the locks live apart from the committed records


def test_a_second_worker_waits_for_the_stage_and_finds_it_done(tmp_path: Path):
    first_in, release, calls = threading.Event(), threading.Event(), []

    def slow() -> dict:
        calls.append("first")
        first_in.set()
        assert release.wait(10)
        return {"by": "first"}

    results = {}
    first = threading.Thread(target=lambda: results.update(a=Ledger(tmp_path).run("train/phone/pps", "k", slow)))
    first.start()
    assert first_in.wait(10)
    second = threading.Thread(target=lambda: results.update(
        b=Ledger(tmp_path).run("train/phone/pps", "k", lambda: calls.append("second") or {"by": "second"})))
    second.start()
    second.join(0.5)
    assert second.is_alive()  # held off while the first runs the stage
    release.set()
    first.join(10), second.join(10)
    assert calls == ["first"] and results == {"a": {"by": "first"}, "b": {"by": "first"}}


def test_other_stages_run_while_one_is_held(tmp_path: Path):
    held, release = threading.Event(), threading.Event()
    worker = threading.Thread(target=lambda: Ledger(tmp_path).run(
        "train/phone/pps", "k", lambda: held.set() or release.wait(10) or {}))
    worker.start()
    assert held.wait(10)
    assert Ledger(tmp_path).run("eval/phone/base", "k", lambda: {"ok": True}) == {"ok": True}
    release.set()
    worker.join(10)


def test_running_is_true_only_while_another_worker_holds_the_stage(tmp_path: Path):
    ledger, held, release, seen = Ledger(tmp_path), threading.Event(), threading.Event(), []
    assert not ledger.running("train/phone/pps")  # never run: no lock file at all
    worker = threading.Thread(target=lambda: ledger.run(
        "train/phone/pps", "k", lambda: held.set() or release.wait(10) or {}))
    worker.start()
    assert held.wait(10)
    seen.append(Ledger(tmp_path).running("train/phone/pps"))
    release.set()
    worker.join(10)
    assert seen == [True] and not ledger.running("train/phone/pps")
