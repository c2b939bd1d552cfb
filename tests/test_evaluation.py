"""Trial bookkeeping: resumable records, success tables, the incremental metric."""

import json

import pytest

from robot.experiments.incremental import attempts_needed, second_success_rate
from robot.experiments.records import RecordLog, format_table, settings_path, success_table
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
