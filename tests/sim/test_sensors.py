"""The F/T sensors fed as a pair give what each sensor fed alone gives, to the bit."""

from __future__ import annotations

import numpy as np

from sim.faults import Dropout, FaultInjector
from sim.sensors import FTSensor, FTSensorPair, FTSensorSpec


def _sensors(fast: float = 1000.0) -> tuple[FTSensor, FTSensor, FaultInjector]:
    rng = np.random.default_rng(5)
    faults = FaultInjector(5)
    spec = FTSensorSpec(spike_probability=0.01)
    return (
        FTSensor(spec, rng, faults.sensors["handle"]),
        FTSensor(FTSensorSpec(rate_hz=fast, spike_probability=0.01), rng, faults.sensors["flange"]),
        faults,
    )


def _state(s: FTSensor) -> tuple[list[float], int, float]:
    return s.value.tolist(), s.seq, s.t_sample_s


def test_the_pair_samples_as_two_sensors_do_across_noise_blocks_dropouts_and_rates() -> None:
    data = np.random.default_rng(9).standard_normal((3000, 12)) * 5.0
    for fast in (1000.0, 250.0):  # the same rate, or one sensor slower than the loop
        h1, f1, faults1 = _sensors(fast)
        h2, f2, faults2 = _sensors(fast)
        pair = FTSensorPair(h2, f2)
        t = 0.0
        for k, raw in enumerate(data):
            t += 0.002
            if k == 1500:  # a dropout of the handle sensor, then cleared
                for faults in (faults1, faults2):
                    faults.add(Dropout(fault="dropout", sensor="handle"), t)
            if k == 1520:
                for faults in (faults1, faults2):
                    for fault in faults.active:
                        faults.remove(fault)
            h1.accumulate(raw[0:6], 2, t)
            f1.accumulate(raw[6:12], 2, t)
            pair.accumulate(raw, 2, t)
            assert _state(h1) == _state(h2)
            assert _state(f1) == _state(f2)
