"""The tick-to-telemetry phase lock (relsvc/align.py), on simulated arrival times."""
import math

import numpy as np
import pytest

from relsvc.align import TelemetryAligner

P = 0.01


def fly(arrivals, n_ticks=3000, lead=1e-3, t0=0.0):
    """Ticks at t0 + k P + shift, moved as the aligner says on ticks that got a new sample.
    Returns per tick (deadline, lead of the newest sample if new, step), the aligner and the
    total shift."""
    al = TelemetryAligner(P, lead)
    arrivals = np.asarray(arrivals)
    shift, seen, out = 0.0, -1, []
    for k in range(n_ticks):
        d = t0 + k * P + shift
        j = int(np.searchsorted(arrivals, d, side="right")) - 1     # newest arrived by d
        if j > seen and j >= 0:
            seen = j
            got = d - arrivals[j]
            step = al.update(got)
            shift += step
            out.append((d, got, step))
        else:
            out.append((d, math.nan, 0.0))
    return np.array(out), al, shift


@pytest.mark.parametrize("phase_ms", [0.1, 3.0, 5.5, 9.2, 9.95])
def test_locks_50_hz_telemetry_to_arrive_the_lead_before_a_tick(phase_ms):
    arrivals = phase_ms * 1e-3 + 0.02 * np.arange(2000) + np.random.default_rng(1).normal(0, 5e-5, 2000)
    out, al, _ = fly(arrivals)
    leads = out[-200:, 1]
    leads = leads[np.isfinite(leads)]
    assert al.locked
    assert np.median(leads) == pytest.approx(1e-3, abs=1e-4)
    assert np.all(np.abs(out[:, 2]) <= 5e-5 + 1e-12)             # never more than 50 us a tick
    periods = np.diff(out[:, 0])
    assert np.all(np.abs(periods - P) <= 5e-5 + 1e-12)


def test_follows_a_clock_drift_of_100_ppm():
    arrivals = 0.004 + 0.02 * (1 + 1e-4) * np.arange(2000)
    out, al, _ = fly(arrivals)
    leads = out[-400:, 1]
    assert al.locked and np.nanmax(np.abs(leads[np.isfinite(leads)] - 1e-3)) < 2e-4


@pytest.mark.parametrize("arrivals", [
    0.033333 * np.arange(1500) + 0.0013,                                      # 30 Hz: phase cycles
    np.sort(np.random.default_rng(2).uniform(0, 30, 1500)),                     # no phase at all
], ids=["30Hz", "random"])
def test_leaves_the_ticks_alone_without_a_steady_phase(arrivals):
    out, al, shift = fly(arrivals)
    assert not al.locked
    assert abs(shift) < 2e-3                # wanders a little at most, never runs away
    assert np.all(np.abs(out[:, 2]) <= 5e-5 + 1e-12)


def test_bad_values():
    with pytest.raises(ValueError):
        TelemetryAligner(P, 0.012)
    al = TelemetryAligner(P)
    assert al.update(math.nan) == 0.0 and al.update(math.inf) == 0.0
