"""`lrlbench render-episode`: a finished job's stored policy replayed off-screen."""

from __future__ import annotations

import pytest
from conftest import lrlbench
from PIL import Image


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory):
    folder = tmp_path_factory.mktemp("episode")
    db = folder / "runs.sqlite"
    result = lrlbench("run", "--algo", "sac", "--preset", "smoke", "--workers", "1",
                      "--db", str(db), cwd=folder)
    assert result.returncode == 0, result.stderr
    return folder, db


def test_the_final_policy_of_a_finished_job_is_rendered_as_an_animation(finished) -> None:
    folder, db = finished
    out = folder / "ep.gif"
    result = lrlbench("render-episode", "--job", "1", "--task", "T3", "--out", str(out),
                      "--db", str(db))
    assert result.returncode == 0, result.stderr
    assert "return" in result.stdout and "41 frames" in result.stdout
    image = Image.open(out)
    assert image.size == (320, 240) and image.n_frames > 1


@pytest.mark.parametrize(("args", "message"), [
    (["--task", "T3", "--after-task", "0"],
     "job 1 kept no checkpoint after task 0: its checkpoint is after task 1"),
    (["--task", "T9"], "task 'T9' is not in job 1's order; valid: T0, T3"),
    (["--task", "T3", "--job", "99"], "99"),
])
def test_what_cannot_be_rendered_is_one_line_and_exit_2(finished, args, message) -> None:
    folder, db = finished
    base = ["render-episode", "--job", "1", "--out", str(folder / "x.gif"), "--db", str(db)]
    result = lrlbench(*base, *args)
    assert result.returncode == 2 and message in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not (folder / "x.gif").exists()
