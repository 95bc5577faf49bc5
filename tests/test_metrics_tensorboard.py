"""TensorBoard event files, written only where tensorboard is installed (the optional
``tensorboard`` extra); the CSV path is tested with the server in test_server.py."""
import pytest

from parameter_server.metrics import MetricsWriter


def test_scalars_reach_a_tensorboard_event_file(tmp_path):
    pytest.importorskip("tensorboard", reason="optional extra: pip install -e '.[tensorboard]'")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    writer = MetricsWriter(tmp_path)
    writer.write({"time": 1.0, "version": 3, "a3c/win_rate": 0.25, "charts/updates_per_s": 40})
    writer.write({"time": 2.0, "version": 7, "a3c/win_rate": 0.5, "charts/updates_per_s": 42})
    writer.close()
    events = EventAccumulator(str(tmp_path / "tb"))
    events.Reload()
    win = [(e.step, e.value) for e in events.Scalars("a3c/win_rate")]
    assert win == [(3, 0.25), (7, 0.5)]
    assert "time" not in events.Tags()["scalars"]


def test_without_tensorboard_the_csv_is_still_written(tmp_path):
    writer = MetricsWriter(tmp_path, tensorboard=False)
    writer.write({"time": 1.0, "version": 1, "a3c/win_rate": 0.0})
    writer.close()
    assert writer.tb is None
    assert (tmp_path / "metrics.csv").read_text().splitlines()[0] == "time,version,a3c/win_rate"
    assert not (tmp_path / "tb").exists()
