"""benchmarks/throughput.py's ratios against the physics ceilings, by hand."""

import pytest

from benchmarks import throughput


def test_two_workers_are_held_to_the_two_process_physics_ceiling():
  # 1 worker: against the ceiling alone.
  assert throughput.per_worker_ratio(3000.0, 6000.0, 1, 1.2) == pytest.approx(0.5)
  # 2 workers on a machine where raw physics in 2 processes reaches 1.2x one: each
  # worker's ceiling is 6000 x 1.2 / 2 = 3600 per CPU second.
  assert throughput.per_worker_ratio(3000.0, 6000.0, 2, 1.2) == pytest.approx(3000 / 3600)
  assert throughput.per_worker_ratio(3000.0, 6000.0, 2, None) == pytest.approx(0.5)


def test_the_study_projection_and_its_bounds():
  projected, bound, perfect = throughput.study_hours(3000.0, 6000.0, 2, 1.5)
  assert projected == pytest.approx(throughput.STUDY_SAMPLES / 6000.0 / 3600)
  assert bound == pytest.approx(throughput.STUDY_SAMPLES / 9000.0 / 3600)
  assert perfect == pytest.approx(throughput.STUDY_SAMPLES / 12000.0 / 3600)
  assert throughput.study_hours(3000.0, 6000.0, 2, None)[1] == pytest.approx(perfect)


def test_the_scaling_is_the_mean_of_the_measurements_around_the_sweep():
  r = {'physics_scaling_before': {'scaling': 1.2}, 'physics_scaling': {'scaling': 1.6}}
  assert throughput.two_process_scaling(r) == pytest.approx(1.4)
  assert throughput.two_process_scaling({'physics_scaling': {'scaling': 1.6}}) == 1.6
  assert throughput.two_process_scaling({}) is None


def test_each_sweep_is_held_to_the_ceilings_measured_around_it():
  r = {'visited': {'sps': 5000.0}, 'visited_after_1w': {'sps': 5500.0},
       'visited_after_2w': {'sps': 6050.0}}
  assert throughput.sweep_ceilings(r, 1) == [5000.0, 5500.0]
  assert throughput.sweep_ceilings(r, 2) == [5500.0, 6050.0]
  assert throughput.sweep_ceilings({'visited': {'sps': 5000.0}}, 1) == []
  # A verdict needs every ceiling around the row to agree.
  assert throughput._judged([True, True]) == 'met'  # pylint: disable=protected-access
  assert throughput._judged([False, False]) == 'NOT met'  # pylint: disable=protected-access
  assert throughput._judged([True, False]).startswith('not judged')  # pylint: disable=protected-access
