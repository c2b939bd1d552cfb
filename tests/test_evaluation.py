"""Trial bookkeeping: resumable records, success tables, the incremental metric."""

import json

import numpy as np
import pytest
from test_experience_db import FINGERPRINT, D, S, random_group

from dgcmjax.experience.database import ExperienceDB
from robot.experiments.incremental import attempts_needed, second_success_rate
from robot.experiments.records import (
    RecordLog,
    forget_unrecorded,
    format_table,
    settings_path,
    success_table,
)
from robot.trial import TrialRecord


def record(trial_id: str, class_name: str, success: bool, reason: str = "success") -> TrialRecord:
    return TrialRecord(trial_id, "dgcm", trial_id.split("/")[0], class_name, 0, 1, success, reason)


def test_record_log_resumes_and_ignores_a_torn_last_line(tmp_path):
    path = tmp_path / "trials.jsonl"
    log = RecordLog(path)
    log.append(record("can-005/0", "can", True))
    log.append(record("can-005/1", "can", False, "slipped"))
    with open(path, "a") as f:
        f.write('{"trial_id": "can-005/2", "succ')  # a run killed mid-write
    again = RecordLog(path)
    assert sorted(again.records) == ["can-005/0", "can-005/1"]
    again.append(record("can-005/2", "can", True))
    assert json.loads(path.read_text().splitlines()[-1])["trial_id"] == "can-005/2"
    assert len(RecordLog(path).records) == 3


def test_a_resumed_run_forgets_what_its_unrecorded_trials_stored(tmp_path):
    """Grasps stored by a trial (or a scene's attempt) whose record was never written go; those
    of recorded trials, of other runs' trials (the prior's) and annotations stay."""
    log = RecordLog(tmp_path / "clutter.jsonl")
    log.append(record("pile/1", "can", False, "slipped"))
    log.append(record("can-005/4", "can", True))
    kept = ["trial:pile/1/0", "trial:can-005/4", "trial:prior:can-000:0", "annotation:can-000:0:1"]
    gone = ["trial:pile/10/0", "trial:packed/1/2", "trial:pile/2/0", "trial:can-005/5"]
    rng = np.random.default_rng(0)
    with ExperienceDB.create(tmp_path / "db", FINGERPRINT, D, S) as db:
        for source in kept + gone:
            rows = random_group(rng, size=2)
            for row in rows:
                row.source = source
            db.add_group(rows)
        assert forget_unrecorded(db, log, ("pile/", "packed/", "can-005/")) == len(gone)
        assert sorted(g.source for g in db.groups()) == sorted(kept)
        assert forget_unrecorded(db, log, ("pile/", "packed/", "can-005/")) == 0


def test_a_record_log_resumes_only_under_the_settings_it_was_started_with(tmp_path):
    path = tmp_path / "trials-dgcm.jsonl"
    noisy = {"depth_noise": True, "seed": 0, "objects": "can"}
    log = RecordLog(path, noisy)
    assert json.loads(settings_path(path).read_text()) == noisy
    log.append(record("can-005/0", "can", True))
    assert len(RecordLog(path, dict(noisy)).records) == 1  # the same settings resume
    with pytest.raises(ValueError, match="depth_noise True then, False now") as error:
        RecordLog(path, {**noisy, "depth_noise": False})
    assert "pass a fresh --out" in str(error.value) and str(path) in str(error.value)
    with pytest.raises(ValueError, match="max_candidates not recorded then, 5 now"):
        RecordLog(path, {**noisy, "max_candidates": 5})  # a field it did not have
    assert json.loads(settings_path(path).read_text()) == noisy  # a refusal changes nothing
    settings_path(path).unlink()  # a log from before settings were kept resumes unchecked
    assert len(RecordLog(path, {"depth_noise": False}).records) == 1
    assert not settings_path(path).exists()
    fresh = tmp_path / "other" / "trials-fused.jsonl"  # a new log keeps whatever it is given
    RecordLog(fresh, {"depth_noise": False})
    assert settings_path(fresh).name == "trials-fused.settings.json"


def test_success_table_counts_per_class_and_reasons():
    rows = [
        record("a/0", "can", True).to_json(),
        record("a/1", "can", False, "slipped").to_json(),
        record("b/0", "mug", False, "unreachable").to_json(),
        record("b/1", "mug", False, "slipped").to_json(),
    ]
    table = success_table(rows)
    assert table["success"] == {"can": 0.5, "mug": 0.0, "overall": 0.25}
    assert table["failures"] == {"slipped": 2, "unreachable": 1}
    assert "overall" in format_table(table, "dgcm").splitlines()[0]


@pytest.mark.parametrize(
    ("successes", "expected"),
    [
        ([False, True, False, True, True, True, False], 2 / 3),  # after the 2nd success: T T F
        ([True, True] + [True] * 9 + [False] * 3, 0.9),  # only the next ten count
        ([False, True, False], None),  # no second success yet
        ([True, True], None),  # nothing after it
    ],
)
def test_rate_after_the_second_success(successes, expected):
    rate = second_success_rate(successes)
    assert rate == (pytest.approx(expected) if expected is not None else None)


@pytest.mark.parametrize(
    "successes, expected",
    [
        ([], 12),
        ([False] * 12, 12),  # never two successes: stop at the minimum
        ([True, True], 12),  # second success at attempt 1: ten more end at attempt 11
        ([False, False, True, False, True], 15),  # second success at 4: attempts 5-14 follow
        ([False] * 11 + [True, True], 22),  # at most minimum + window
    ],
)
def test_the_incremental_run_goes_on_until_ten_attempts_follow_the_second_success(
    successes, expected
):
    assert attempts_needed(successes, 12) == expected
