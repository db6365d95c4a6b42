"""The suite file: the shipped data and every promised validation error."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from lrlbench.envs import SuiteError, load_suite

SHIPPED = Path(__file__).parents[1] / "tasks" / "dclaw10.toml"


def test_shipped_suite_matches_the_paper(suite):
    assert list(suite.tasks) == [f"T{i}" for i in range(10)]
    assert [t.shape for t in suite.tasks.values()] == [
        "square plate", "paddle", "long bar", "3-prong", "4-prong cross", "6-point star",
        "triangle", "pentagon", "hexagon", "5-point star"]
    assert suite.orders["forward"] == tuple(f"T{i}" for i in range(10))
    assert suite.orders["reverse"] == tuple(f"T{i}" for i in reversed(range(10)))
    assert suite.orders["shuffled"] == ("T3", "T1", "T7", "T4", "T2", "T0", "T8", "T9", "T5",
                                        "T6")
    assert suite.timing.physics_timestep == 0.0025 and suite.timing.substeps == 40
    assert suite.timing.episode_steps == 40
    assert suite.claw.kp == 10.0
    assert suite.claw.max_joint_speed == pytest.approx(math.pi)
    assert suite.valve.start_angle == 0.0 and suite.valve.target_angle == pytest.approx(math.pi)
    r = suite.reward
    assert (r.target_dist, r.pose_diff, r.joint_vel, r.bonus_small, r.bonus_big) == (
        -5.0, -1.0, -1.0, 10.0, 50.0)
    assert (r.bonus_small_threshold, r.bonus_big_threshold) == (0.25, 0.10)


def test_user_file_of_the_same_schema_loads(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(SHIPPED.read_text().replace('name = "dclaw10"', 'name = "mine"'))
    assert load_suite(path).name == "mine"


def _broken(tmp_path: Path, old: str, new: str) -> Path:
    text = SHIPPED.read_text()
    assert old in text, old
    path = tmp_path / "broken.toml"
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize(("old", "new", "message"), [
    ("kp = 10.0", "", r"broken\.toml: claw\.kp: missing required field"),
    ('type = "box", size = [0.05', 'type = "cone", size = [0.05',
     r"tasks\[0\]\.geoms\[0\]\.type: unknown geom type 'cone'; valid: box, cylinder, sphere"),
    ("size = [0.05, 0.05, 0.02]", "size = [0.05, -0.05, 0.02]",
     r"tasks\[0\]\.geoms\[0\]\.size: every value must be in \(0, 1\]"),
    ('id = "T1"', 'id = "T0"', r"tasks\[1\]\.id: duplicate task id 'T0'"),
    ('forward = ["T0"', 'forward = ["T42"',
     r"orders\.forward: unknown task 'T42'; valid: T0, T1"),
    ("substeps = 40", "substeps = 0", r"timing\.substeps: must be in \[1, 1000\], got 0"),
    ("episode_steps = 40", 'episode_steps = "forty"', r"timing\.episode_steps: expected an int"),
    ("[[0.02427, -0.01763], [0.08, 0.0], [0.02427, 0.01763]]",
     "[[0.02427, 0.01763], [0.08, 0.0], [0.02427, -0.01763]]",
     r"tasks\[9\]\.geoms\[1\]\.vertices: must form a convex polygon"),
    # Hostile or absurd values: refused before anything is built, with the valid range.
    ("hinge_damping = 0.1", "hinge_damping = nan",
     r"valve\.hinge_damping: must be in \[0, 1000\], got nan"),
    ("target_dist = -5.0", "target_dist = inf",
     r"reward\.target_dist: must be in \[-10000, 10000\], got inf"),
    ("joint_ranges = [[-0.48, 0.48]", 'joint_ranges = [["-0.48", "0.48"]',
     r"claw\.joint_ranges: expected 3 \[low, high\] pairs of numbers in \[-100, 100\]"),
    ("episode_steps = 40", "episode_steps = 4_000_000_000",
     r"timing\.episode_steps: must be in \[1, 10000\], got 4000000000"),
    ('type = "polygon", sides = 3, size = [0.075, 0.02] }',
     'type = "polygon", sides = 100000000, size = [0.075, 0.02] }',
     r"geoms\[0\]\.sides: must be in \[3, 64\], got 100000000"),
    ('id = "T1"', 'id = "../T1"',
     r"tasks\[1\]\.id: expected 1 to 32 letters, digits, '_' or '-', got '\.\./T1'"),
    ('id = "T1"', 'id = "a/b"', r"tasks\[1\]\.id: expected 1 to 32 letters"),
    ("\nmass = 0.05", "\nmass = true", r"valve\.mass: expected a number in \(0, 100\], got True"),
])
def test_malformed_suite_gives_one_line_naming_file_and_field(tmp_path, old, new, message):
    with pytest.raises(SuiteError) as info:
        load_suite(_broken(tmp_path, old, new))
    text = str(info.value)
    assert "\n" not in text
    assert re.search(message, text), text


def test_unreadable_and_invalid_toml(tmp_path):
    with pytest.raises(SuiteError, match=r"missing\.toml: cannot read suite file"):
        load_suite(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = ")
    with pytest.raises(SuiteError, match=r"bad\.toml: not valid TOML"):
        load_suite(bad)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe name = 1")
    with pytest.raises(SuiteError, match=r"binary\.toml: not a suite file \(not UTF-8"):
        load_suite(binary)
    with pytest.raises(SuiteError, match=r"zero: not a suite file \(larger than 1 MiB"):
        load_suite("/dev/zero")


def test_user_task_order_is_checked(suite):
    assert suite.check_order(["T3", "T1"]) == ("T3", "T1")
    with pytest.raises(SuiteError, match="unknown task 'T10'; valid: T0, T1"):
        suite.check_order(["T3", "T10"])
    with pytest.raises(SuiteError, match="repeats task 'T3'"):
        suite.check_order(["T3", "T3"])


def test_a_user_file_named_like_the_shipped_one_is_recorded_as_the_users(tmp_path, monkeypatch):
    """`--suite dclaw10.toml` in the working directory is the user's file, and `resume`
    (which reloads the recorded path) must load that file again, not the shipped suite."""
    from lrlbench.cli.common import load_recorded_suite

    monkeypatch.chdir(tmp_path)
    (tmp_path / "dclaw10.toml").write_text(
        SHIPPED.read_text().replace('name = "dclaw10"', 'name = "mine"'))
    recorded = load_suite(Path("dclaw10.toml")).path
    assert recorded == "./dclaw10.toml"
    assert load_recorded_suite(recorded).name == "mine"
    assert load_recorded_suite(load_suite().path).name == "dclaw10"
