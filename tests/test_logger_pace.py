"""A lockstep controller keeps pace with the gateway logger, and a run whose bus log misses SYNC
cycles says so: the logger's progress file (every SYNC received), the controller's wait on it
(bounded, and given up when the logger stops reporting), the run summary's check."""

from __future__ import annotations

import json

import can

from can_bridge.controller_node import LoggerPace
from can_bridge.logger import make_logger
from can_bridge.run import RunConfig, _combine


class FakeLogger:
    """A progress file whose SYNC count a fake ``sleep`` advances by ``per_sleep``."""

    def __init__(self, path, seen: int = 0, per_sleep: int = 0):
        self.path, self.seen, self.per_sleep = path, seen, per_sleep
        self.t = 0.0
        self.sleeps = 0
        self.write()

    def write(self):
        self.path.write_text(json.dumps({"frames": 5 * self.seen, "syncs_seen": self.seen}))

    def clock(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.sleeps += 1
        self.t += s
        self.seen += self.per_sleep
        self.write()

    def pace(self, **kw) -> LoggerPace:
        return LoggerPace(str(self.path), clock=self.clock, sleep=self.sleep, **kw)


def test_no_wait_while_the_logger_is_within_the_lag(tmp_path):
    lg = FakeLogger(tmp_path / "p.json", seen=0)
    pace = lg.pace(max_lag=100)
    for sent in range(101):
        pace.wait(sent)
    assert lg.sleeps == 0 and pace.waits == 0 and pace.seen == 0  # not even read


def test_a_lagging_logger_holds_the_sync_until_it_is_within_the_lag(tmp_path):
    lg = FakeLogger(tmp_path / "p.json", seen=0, per_sleep=40)
    pace = lg.pace(max_lag=100)
    pace.wait(300)  # 300 ahead: wait until the logger has 200 (5 sleeps of 40)
    assert 300 - pace.seen <= 100 and pace.seen == 200 and lg.sleeps == 5
    assert pace.waits == 1 and abs(pace.waited_s - 0.025) < 1e-9 and pace.timeouts == 0
    d = pace.as_dict()
    assert d["logger_syncs_seen"] == 200 and d["waits"] == 1 and d["gave_up"] is None


def test_a_wait_is_bounded_and_a_silent_logger_is_given_up(tmp_path):
    lg = FakeLogger(tmp_path / "p.json", seen=0, per_sleep=1)  # far too slow
    pace = lg.pace(max_lag=100, wait_max_s=0.5, stale_s=1.0)
    pace.wait(10_000)
    assert pace.timeouts == 1 and 0.5 <= lg.t < 0.52  # below a lockstep drive's 1 s deadline
    lg.per_sleep = 0  # the logger stops reporting
    for k in range(5):
        lg.t += 1.0  # a later cycle (the 20 ms read interval has passed)
        pace.wait(10_001 + k)
    assert pace.gave_up and "unchanged for 1 s" in pace.gave_up
    before = lg.sleeps
    lg.t += 1.0
    pace.wait(20_000)
    assert lg.sleeps == before  # not waited for again


def test_a_missing_or_half_written_progress_file_keeps_the_last_count(tmp_path):
    path = tmp_path / "p.json"
    pace = LoggerPace(str(path), max_lag=10, wait_max_s=0.0)
    pace.wait(50)  # no file yet: the count stays 0, no exception
    assert pace.seen == 0 and pace.timeouts == 1
    path.write_text('{"syncs_seen": 4')
    pace._next_read = 0.0
    pace.wait(50)
    assert pace.seen == 0
    path.write_text('{"syncs_seen": 45}')
    pace._next_read = 0.0
    pace.wait(50)
    assert pace.seen == 45


def sync() -> can.Message:
    return can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)


def tpdo1(enabled: bool) -> can.Message:
    word = 0x0027 if enabled else 0x0021
    data = word.to_bytes(2, "little") + bytes(6)
    return can.Message(arbitration_id=0x181, data=data, is_extended_id=False)


def road_start_logger(out, progress):
    """A lockstep run's logger: ``out`` from the road's start, startup.log beside it."""
    return make_logger(
        [out],
        start_at="enabled",
        startup_outputs=[out.parent / "startup.log"],
        progress_path=progress,
        time_base="sync",
        period_s=0.005,
    )


def test_the_progress_file_counts_every_sync_the_startup_logs_too(tmp_path):
    progress = tmp_path / "progress.json"
    lg = road_start_logger(tmp_path / "bus.log", progress)
    for enabled in (False, False, True, True, True):  # 2 cycles before the road's start
        lg.on_message(sync())
        lg.on_message(tpdo1(enabled))
    lg.on_message(can.Message(arbitration_id=0x080, is_remote_frame=True, is_extended_id=False))
    lg.flush()
    p = json.loads(progress.read_text())
    assert p["syncs_seen"] == 5 and p["started"], p  # not the remote frame: no SYNC sent
    lg.close()


def summary(sent: int, main: int, startup: int) -> dict:
    return {
        "controller": {"exit_code": 0, "counts": {"syncs_sent": sent}},
        "drive": {},
        "logger": {"per_id": {"0x080": main}, "startup": {"per_id": {"0x080": startup}}},
    }


def test_a_run_whose_log_misses_sync_cycles_is_not_a_clean_run():
    whole = _combine(RunConfig(), summary(1007, 1004, 3))
    assert whole["exit_code"] == 0 and whole["problems"] == []
    short = _combine(RunConfig(), summary(40007, 28743, 3))
    assert short["exit_code"] == 1
    assert short["problems"] == [
        "the bus log misses 11261 of the 40007 SYNC cycles (the logger fell behind the bus)"
    ]
    # a spoofed extra SYNC on the bus is no missing one
    assert _combine(RunConfig(), summary(10, 9, 3))["problems"] == []


def test_a_logger_behind_the_bus_reports_between_flushes_and_when_caught_up(tmp_path, monkeypatch):
    """The count a waiting controller reads moves every 2048 frames while the logger works off
    a backlog, and as soon as the bus has nothing queued (rate-limited to every 10 ms), not only
    at the 4-per-second flushes."""
    from can_bridge import logger as logger_mod

    now = [100.0]
    monkeypatch.setattr(logger_mod.time, "monotonic", lambda: now[0])
    progress = tmp_path / "progress.json"
    lg = road_start_logger(tmp_path / "bus.mcap", progress)

    def seen() -> int:
        return json.loads(progress.read_text())["syncs_seen"]

    for enabled in [False] + [True] * 1100:  # 2202 frames, no flush (the clock stands still)
        lg.on_message(sync())
        lg.on_message(tpdo1(enabled))
    assert seen() == 1024  # written at frame 2048
    lg.caught_up()  # within 10 ms of that write: not rewritten
    assert seen() == 1024
    now[0] += 0.011
    lg.caught_up()
    assert seen() == 1101
    for _ in range(3):
        lg.on_message(sync())
    lg.caught_up()
    assert seen() == 1101
    now[0] += 0.011
    lg.caught_up()
    assert seen() == 1104
    lg.close()


def test_one_default_lag_for_the_controller_the_run_and_the_cli():
    from can_bridge.controller_node import PACE_LAG_SYNCS, ControllerConfig
    from pals_cli import bridge

    assert ControllerConfig().pace_lag_syncs == RunConfig().pace_lag_syncs == PACE_LAG_SYNCS
    assert bridge.PACE_LAG_SYNCS == PACE_LAG_SYNCS
    assert LoggerPace("unused").max_lag == PACE_LAG_SYNCS
