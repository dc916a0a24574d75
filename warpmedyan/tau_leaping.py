"""The tau-leaping engine: the NRM engine's network, copy numbers and filament pool, advanced by leaps
(kernels/tau_leaping.py has the method and its bounds)."""

from __future__ import annotations

import numpy as np
import warp as wp

from .chemistry import NRMEngine, ReactionNetwork
from .kernels import tau_leaping as kt

__all__ = ["TauLeapEngine", "CRITICAL_COPIES", "EXACT_BELOW"]

CRITICAL_COPIES = 10
"""A channel with a reactant below this many copies fires exactly (Cao et al. 2005 use n_c = 10)."""

LEAPS_PER_CHECK = 8
"""Leaps launched between two host reads of the clocks."""

EXACT_BELOW = {"cpu": 500.0, "cuda": 50.0}
"""Default ``exact_below`` by device: a window whose first leap would fire fewer events than this
(expected, in every replica) runs with the exact NRM instead. About where a leap and that many NRM
events cost the same (docs/chemistry.md §7): on one CPU thread a leap costs about as much as 550 NRM
events; on an H100 a leap of the ring scene took 0.65 ms and one-thread NRM events about 11 µs."""


class TauLeapEngine(NRMEngine):
    """Tau-leaping with accuracy ``epsilon`` (ε of Cao et al. 2006; 0.03 is their recommendation).

    A leap costs a few launches whatever it fires, so where leaps would be short the exact NRM is
    faster, and exact. As Cao, Gillespie & Petzold (2006) switch to exact steps when a leap would fire
    only a few events, each window first estimates the events its first leap would fire
    (kernels/tau_leaping.py ``events_per_leap``); below ``exact_below`` in every replica the window
    runs with the NRM (fresh waiting times: exact, the process being Markov). ``exact_below = 0``
    always leaps; None takes :data:`EXACT_BELOW` of the device.

    Same interface as :class:`NRMEngine`; ``leaps()`` and ``dropped()`` count accepted leaps and filament
    firings dropped for lack of a reactant or a weight within a leap (zero in a sound run), and
    ``exact_windows`` the windows run with the NRM."""

    def __init__(self, network: ReactionNetwork, counts: np.ndarray, device: str, seed: int, replicas: int = 1,
                 filaments=None, binding=None, epsilon: float = 0.03, critical: int = CRITICAL_COPIES,
                 exact_below: float | None = None):
        if network.has_fans:
            raise ValueError("tau-leaping reads a diffusion channel per direction: build the network with "
                             "ReactionNetwork.add_diffusion(per='direction') (scene: chemistry.diffusion_channels)")
        if exact_below is None:
            exact_below = EXACT_BELOW["cpu" if wp.get_device(device).is_cpu else "cuda"]
        self.epsilon, self.critical, self.exact_below = float(epsilon), int(critical), float(exact_below)
        self.exact_windows = 0
        super().__init__(network, counts, device, seed, replicas, filaments, binding)
        m, n = max(network.channels, 1), max(network.slots, 1)
        z = lambda size, dt: wp.zeros(size, dtype=dt, device=device)  # noqa: E731
        self.flag, self.fires = z(replicas * m, wp.int32), z(replicas * m, wp.int32)
        self.channel_rng = z(replicas * m, wp.uint32)
        self.mu, self.sigma2 = z(replicas * n, wp.float64), z(replicas * n, wp.float64)
        self.delta = z(replicas * n, wp.int32)
        self.scale = wp.full(replicas, 1.0, dtype=wp.float64, device=device)
        self.leap, self.chosen, self.gain = z(replicas, wp.float64), z(replicas, wp.int32), z(replicas, wp.float64)
        self.accepted, self.dropped_events = z(replicas, wp.int64), z(replicas, wp.int64)
        actions = [j for j in range(network.channels) if network.action[j]]
        self.n_actions = len(actions)
        self.actions = wp.array(actions or [0], dtype=wp.int32, device=device)
        order = np.zeros(n, dtype=np.int32)  # 0: not a reactant of any channel, left out of the bound
        for j in range(network.channels):
            r0, r1 = network.r0[j], network.r1[j]
            for s in {r0, r1} - {-1}:
                order[s] = max(order[s], 1 if r1 < 0 else (3 if r0 == r1 else 2))
            if network.action[j] and network.aux[j] >= 0 and r1 >= 0:
                order[network.aux[j]] = max(order[network.aux[j]], 2)
        self.order = wp.array(order, dtype=wp.int32, device=device)

    def _start(self) -> None:
        """Leaps keep no schedule: propensities are recomputed at every leap."""

    def launch_advance(self, t: float, deferred: list | None = None) -> None:
        """All of :meth:`advance_to`: a leap's acceptance is checked on the host, so nothing overlaps
        (and nothing is deferred)."""
        self.advance_to(t)

    def stalled(self, counters: list | None = None) -> bool:
        """Never: :meth:`launch_advance` went all the way."""
        return False

    def counter_arrays(self) -> list:
        """Nothing for :meth:`stalled` to read."""
        return []

    def arrive(self, t: float) -> None:
        """Nothing is left after :meth:`launch_advance`, which set the clock."""

    def advance_to(self, t: float) -> None:
        """Advance every replica to time t (s) in leaps, or exactly where leaps would be short."""
        t_end = wp.float64(t)
        self.window += 1
        self._reseed()
        net = self.network
        if net.channels and not self._leaping_pays(t_end):
            self.exact_windows += 1
            NRMEngine._start(self)
            self._advance_launch(t_end)
            while NRMEngine.stalled(self):
                self.relaunch(t)
        elif net.channels:
            window_seed = (self.seed * 1000003 + self.window * 2654435761) & 0x7FFFFFFF
            self._launches(kt.reseed_channels, self.replicas * net.channels, [window_seed, net.channels],
                           [self.channel_rng])
            while True:
                pools = self._pools()  # room for this batch; a leap that still runs out drops and counts
                for _ in range(LEAPS_PER_CHECK):
                    self._leap(t_end, pools)
                self._after_launch()
                if self.schedule.time.numpy().min() >= float(t_end):
                    break
        else:
            self.schedule.time.fill_(float(t_end))
        self.clock = float(t_end)

    def _leaping_pays(self, t_end: wp.float64) -> bool:
        """Whether some replica's next leap would fire at least ``exact_below`` events (one host read)."""
        if self.exact_below <= 0.0:
            return True
        net, sc = self.net, self.schedule
        self._launches(kt.leap_rates, (self.replicas, self.network.channels),
                       [net, sc, self._weights(), self.critical, t_end], [self.flag, self.mu, self.sigma2])
        self._launches(kt.events_per_leap, self.replicas,
                       [net, sc, self.order, wp.float64(self.epsilon), t_end, self.flag, self.mu, self.sigma2],
                       [self.gain])
        self.mu.zero_()  # the first leap accumulates them again
        self.sigma2.zero_()
        return bool(self.gain.numpy().max() >= self.exact_below)

    def _leap(self, t_end, pools) -> None:
        net, sc, R = self.net, self.schedule, self.replicas
        pool, bp, x, free = pools
        m = self.network.channels
        self._launches(kt.leap_rates, (R, m), [net, sc, pool.weights, self.critical, t_end],
                       [self.flag, self.mu, self.sigma2])
        self._launches(kt.leap_size, R, [net, sc, self.order, wp.float64(self.epsilon), t_end, self.flag, self.mu,
                                         self.sigma2, self.scale], [self.leap, self.chosen])
        self._launches(kt.leap_fire, (R, m), [net, sc, t_end, self.flag, self.leap, self.chosen, self.channel_rng],
                       [self.fires, self.delta])
        self._launches(kt.leap_commit, R, [net, sc, pool, bp, x, free, t_end, self.actions, self.n_actions, self.fires,
                                           self.leap, self.delta, self.mu, self.sigma2, self.scale, self.accepted,
                                           self.dropped_events])

    def leaps(self) -> np.ndarray:
        """(replicas,) accepted leaps so far."""
        return self.accepted.numpy()

    def dropped(self) -> np.ndarray:
        """(replicas,) filament firings dropped within leaps."""
        return self.dropped_events.numpy()
