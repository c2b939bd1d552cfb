#!/usr/bin/env bash
# Every probe of the reliability round (docs/reliability.md) in a few minutes: each is
# the test that reproduces one defect, run against this checkout. The next round starts here:
# add its probes below. About 5 minutes on two cores; --quick leaves out the three slow ones
# (two multi-process kills, a loader worker killed mid-run), about 2 minutes less.
#
#   bash scripts/probe_reliability.sh [--quick] [pytest options]
set -euo pipefail
cd "$(dirname "$0")/.."
python=${DGCM_PYTHON:-.venv/bin/python}
marks="slow or not slow"
if [ "${1:-}" = --quick ]; then
  marks="not slow"
  shift
fi

probes=(
  # 1. A trial resume under another protocol (--config.objects) is refused.
  "tests/test_trials.py::test_a_resume_under_another_protocol_is_refused_and_a_subset_repeats_its_seeds"
  # 2. kill -9 of a trainer with loader workers leaves no process and nothing in /dev/shm.
  "tests/test_train_reliability.py::test_a_killed_trainer_leaves_no_process_and_no_shared_memory"
  "tests/test_loader.py::test_a_worker_ends_when_the_process_it_serves_ends"
  # 3. A killed loader worker is replaced and its batches made again (or, past 3, one line).
  "tests/test_loader.py::test_a_killed_worker_is_replaced_and_its_batches_made_again"
  "tests/test_loader.py::test_workers_that_keep_dying_end_the_loader_with_one_message"
  "tests/test_train_reliability.py::test_a_killed_loader_worker_is_replaced_and_the_run_follows_its_trajectory"
  # 4, 5. propose: impossible cameras, non-real depth, oversized images, -k < 1.
  "tests/test_propose.py::test_impossible_cameras_and_depths_are_refused_in_one_line"
  "tests/test_propose.py::test_a_transferred_grasp_beyond_the_cameras_range_is_no_proposal"
  "tests/test_preprocess.py::test_a_camera_that_puts_the_object_out_of_range_is_refused"
  "tests/test_preprocess.py::test_bad_input_gets_a_clear_error"
  # 6. The viewer's crafted grasps.json fields.
  "tests/test_view.py::test_crafted_grasps_json_fields_are_one_message"
  # 7, 11. A tampered dataset ends training in one line; a manifest unlike its config is refused.
  "tests/test_train_reliability.py::test_a_tampered_dataset_ends_training_in_one_line"
  "tests/test_dataset.py::test_a_hand_edited_manifest_is_refused_naming_the_field"
  # 8-10. Multi-process: listening, joining, ports in use, mismatches, a process lost mid-run.
  "tests/test_multiprocess_failures.py"
)
exec "$python" -m pytest -p no:cacheprovider -m "$marks" -rfE "$@" "${probes[@]}"
