"""``reproduce`` flies its trials on the sweep engine's workers: an interrupt keeps the finished trials
(experiments.flights.kept_trials) and the rerun flies only the others, with the same results."""

from __future__ import annotations

import pytest

from rotorswarm.experiments.flights import Flight, kept_trials, run_flights


def _flights() -> list[Flight]:
    return [Flight(c, "hover", k, seed=100 + k, duration=1.0) for k in range(3) for c in ("geotrack", "robor+")]


def test_interrupted_run_flights_keeps_finished_trials_and_resumes(tmp_path):
    flights = _flights()
    calls: list[tuple[int, int]] = []

    def stop_after_two(done: int, total: int) -> None:
        calls.append((done, total))
        if done == 2:
            raise KeyboardInterrupt  # what Ctrl-C between two finished trials raises here

    with kept_trials(tmp_path / "trials") as store, pytest.raises(KeyboardInterrupt):
        run_flights(flights, jobs=2, progress=stop_after_two)
    kept = sorted(store.glob("*.pkl"))
    assert len(kept) == 2 and not list(store.glob(".*.tmp"))
    stamps = {p.name: p.stat().st_mtime_ns for p in kept}
    calls.clear()
    with kept_trials(store):
        resumed = run_flights(flights, jobs=2, progress=lambda d, n: calls.append((d, n)))
    assert calls[0] == (2, 6) and calls[-1] == (6, 6) and len(calls) == 5  # 2 reused, 4 flown
    assert {p.name: p.stat().st_mtime_ns for p in kept} == stamps  # the kept trials were not flown again
    fresh = run_flights(flights, jobs=1)
    for (fa, ia, la), (fb, ib, lb) in zip(resumed, fresh):
        assert fa == fb and ia["sim_time_s"] == ib["sim_time_s"]
        assert (la["position"] == lb["position"]).all()
