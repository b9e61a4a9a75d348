"""The benchmarks run in smoke mode (tiny sizes) so they cannot rot; no timing is asserted."""

from benchmarks import bench_simulate


def test_simulation_benchmark_smoke():
    text = bench_simulate.main(smoke=True)
    assert "forced_response" in text and "× real time" in text
