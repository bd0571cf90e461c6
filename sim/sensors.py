"""A 6-axis force/torque sensor as a real one is read: raw, sensor frame, noise, bias, own rate.

Between its samples the sensor averages the physics steps (the anti-alias filter a real DAQ has);
each sample carries a sequence number and a timestamp so the controller's watchdog can tell a stale
sensor from a live one.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from sim.faults import SensorFaults


class FTSensorSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    rate_hz: float = Field(default=1000.0, ge=10.0, le=10000.0)
    force_noise_n: float = Field(default=0.05, ge=0.0, le=5.0)
    torque_noise_nm: float = Field(default=0.002, ge=0.0, le=1.0)
    bias_scale_n: float = Field(default=2.0, ge=0.0, le=50.0)
    spike_probability: float = Field(default=2e-4, ge=0.0, le=0.1)
    spike_n: float = Field(default=8.0, ge=0.0, le=200.0)


class FTSensor:
    def __init__(
        self, spec: FTSensorSpec, rng: np.random.Generator, faults: SensorFaults | None = None
    ) -> None:
        self.spec = spec
        self._rng = rng
        self.bias = np.concatenate(
            [
                rng.uniform(-1, 1, 3) * spec.bias_scale_n,
                rng.uniform(-1, 1, 3) * 0.05 * spec.bias_scale_n,
            ]
        )
        self._period = 1.0 / spec.rate_hz
        self._acc = np.zeros(6)
        self._n_acc = 0
        self._next_t = 0.0
        self.value = self.bias.copy()
        self.seq = 0
        self.t_sample_s = 0.0
        self.faults = faults  # what is injected into this sensor (sim/faults.py)
        self._noise = np.zeros((0, 6))
        self._noise_i = 0

    def _next_noise(self) -> np.ndarray:
        # Drawn in blocks: one generator call per sample costs more than the rest of the sample.
        if self._noise_i >= len(self._noise):
            block = self._rng.standard_normal((1024, 6))
            block[:, :3] *= self.spec.force_noise_n
            block[:, 3:] *= self.spec.torque_noise_nm
            spikes = self._rng.random(1024) < self.spec.spike_probability
            axes = self._rng.integers(0, 3, size=1024)
            signs = np.where(self._rng.random(1024) < 0.5, 1.0, -1.0)
            block[np.flatnonzero(spikes), axes[spikes]] += self.spec.spike_n * signs[spikes]
            block += self.bias  # the bias rides on every sample
            self._noise = block
            self._noise_i = 0
        row = self._noise[self._noise_i]
        self._noise_i += 1
        return row

    def restart(self, t_s: float) -> None:
        """Start sampling afresh at cell time t_s (after a reset of the simulation)."""
        self._acc[:] = 0.0
        self._n_acc = 0
        self._next_t = t_s

    def accumulate(self, raw_sum: np.ndarray, n_steps: int, t_s: float) -> None:
        """Feed the sum (6,) of n_steps physics steps' true readings; emit a sample when due.

        A sample is the mean of the steps since the previous one (a DAQ's anti-alias average);
        several samples due within one control period appear as one, with the sequence number
        advanced by the count.
        """
        faults = self.faults
        next_t = self._next_t
        t = t_s + 1e-12
        if t < next_t or (faults is not None and faults.dropout is not None and faults.drops(t_s)):
            self._acc += raw_sum
            self._n_acc += n_steps
            return
        if self._n_acc:
            acc = self._acc
            acc += raw_sum
            sample = acc * (1.0 / (self._n_acc + n_steps))
            acc[:] = 0.0
            self._n_acc = 0
        else:
            sample = raw_sum * (1.0 / n_steps)
        i = self._noise_i
        noise = self._noise
        if i >= len(noise):
            self._next_noise()  # refills the block and returns its first row
            noise = self._noise
            i = 0
        sample += noise[i]
        self._noise_i = i + 1
        if faults is not None and faults.any:
            sample = faults.apply(sample, self.value, t_s)
        self._sampled(sample, t, t_s)

    def _sampled(self, sample: np.ndarray, t: float, t_s: float) -> None:
        """Publish `sample`, taken at cell time t_s, and move the clock past t (t_s plus a hair):
        the sequence number advances by the samples due since the last, and after a pause no
        burst of samples is owed."""
        self.value = sample
        self.t_sample_s = t_s
        next_t, period = self._next_t, self._period
        due = 1 + int((t - next_t) / period)
        self.seq += due
        next_t += due * period
        self._next_t = next_t if next_t >= t_s else t_s + period


class FTSensorPair:
    """Both sensors fed from one sum (12,) of physics steps: the first sensor's six channels, then
    the second's.

    The common case (both due this period, nothing held over from a period without a sample,
    nothing injected, the same noise row next) is one pass over twelve channels: a sample that is
    the same arithmetic as each sensor's own `accumulate`, element by element, so the same values
    to the bit; the two samples are views of one array. Anything else goes through each sensor's
    `accumulate`, first sensor first, as separate calls would (so the shared generator draws the
    noise blocks in the same order; once one sensor has missed samples the two noise rows no
    longer line up, and the pair stays on that path). Measured in isolation: two `accumulate`
    calls 6.2-6.5 us a tick, one call here 4.4-4.7.
    """

    def __init__(self, first: FTSensor, second: FTSensor) -> None:
        self.first = first
        self.second = second
        # Both noise blocks side by side (1024, 12), and the two blocks it was stacked from.
        self._noise = np.zeros((0, 12))
        self._noise_from: tuple[np.ndarray, np.ndarray] | None = None

    def accumulate(self, raw_sum: np.ndarray, n_steps: int, t_s: float) -> None:
        a, b = self.first, self.second
        fa, fb = a.faults, b.faults
        t = t_s + 1e-12
        i = a._noise_i
        na, nb = a._noise, b._noise
        if (
            (fa is not None and fa.any)
            or (fb is not None and fb.any)
            or t < a._next_t
            or t < b._next_t
            or a._n_acc
            or b._n_acc
            or i != b._noise_i
            or i >= len(na)
            or i >= len(nb)
        ):
            a.accumulate(raw_sum[0:6], n_steps, t_s)
            b.accumulate(raw_sum[6:12], n_steps, t_s)
            return
        src = self._noise_from
        if src is None or src[0] is not na or src[1] is not nb:
            self._noise = np.hstack((na, nb))  # once per block of 1024 samples
            self._noise_from = (na, nb)
        sample = raw_sum * (1.0 / n_steps)
        sample += self._noise[i]
        a._noise_i = b._noise_i = i + 1
        a._sampled(sample[0:6], t, t_s)
        b._sampled(sample[6:12], t, t_s)
