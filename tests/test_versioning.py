"""The commit recorded with every result: `+dirty` for changed code, not for the benchmark's own report files."""
import subprocess

from ppsmm.versioning import commit_at_start, git_commit


def git(root, *args):
    subprocess.run(["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=root, check=True,
                   capture_output=True)


def checkout(root) -> str:
    """A one-commit repository with code and a results folder; returns its sha."""
    (root / "results").mkdir()
    (root / "code.py").write_text("x = 1\n")
    (root / "results" / "REPORT.md").write_text("old\n")
    git(root, "init", "-q")
    git(root, "add", ".")
    git(root, "commit", "-qm", "init")
    return subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True).stdout.strip()


def test_commit_is_dirty_for_code_changes_but_not_for_results(tmp_path):
    sha = checkout(tmp_path)
    assert git_commit(tmp_path) == sha
    (tmp_path / "results" / "REPORT.md").write_text("rewritten by a bench run\n")
    assert git_commit(tmp_path) == sha
    (tmp_path / "code.py").write_text("x = 2\n")
    assert git_commit(tmp_path) == sha + "+dirty"


def test_outside_a_checkout_the_commit_is_unknown(tmp_path):
    assert git_commit(tmp_path / "nowhere") == "unknown"


def test_the_commit_at_start_stays_when_the_checkout_moves_under_the_process(tmp_path):
    sha = checkout(tmp_path)
    assert commit_at_start(tmp_path) == sha
    (tmp_path / "code.py").write_text("x = 2\n")
    git(tmp_path, "commit", "-qam", "moved on")
    assert git_commit(tmp_path) != sha and commit_at_start(tmp_path) == sha
