"""A policy stepped on a thread of its own, one control tick behind the loop that feeds it.

On a policy tick the control loop builds the observation and hands it over (:meth:`PolicyThread.submit`: a copy and
one lock release); the thread runs the network (ONNX Runtime lets go of the GIL while it does) and the loop takes the
actions on a later tick (:meth:`PolicyThread.poll`: two integer reads). The network's cost, most of a policy tick's
and several times larger on a cold cache, leaves the control thread; the actions reach the motors one command tick
(2 ms at 500 Hz) later than inline, within the command latency the reference policy's training draws (1 to 3 ticks).

One step is in flight at a time. The control thread never waits on a wall clock: actions not back by the tick after
the hand-over are late (the previous targets hold), a step due meanwhile is skipped, and a step out longer than the
robot config's state timeout is a stalled policy, which the loop damps. On a simulated clock the loop does wait
(:meth:`PolicyThread.wait`), so a lockstep run is the same whatever the host does.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np

from masq_deploy.runtime.clock import CONTROL_PRIORITY, set_realtime

log = logging.getLogger(__name__)
#: The policy thread's SCHED_FIFO priority on the robot: one below the control thread's, above everything else, so
#: the network runs as soon as a CPU is free and never ahead of the control thread on its CPU.
POLICY_PRIORITY = CONTROL_PRIORITY - 1
#: Steps whose wall time :meth:`PolicyThread.step_times_us` keeps (the newest), about 80 s at 50 Hz.
STEP_TIMES_KEPT = 4096


class PolicyThread:
    """Steps ``policy`` on its own thread, one step at a time.

    Start it before the control thread takes a CPU of its own (``--cpu``), so it runs on the others.

    Args:
        policy: The policy (:class:`~masq_deploy.runtime.onnx_policy.OnnxPolicy` or a stand-in with ``contract``,
            ``reset()`` and ``step(obs)``); from :meth:`start` on only this thread calls it.
        name: The thread's name.
        priority: SCHED_FIFO priority the thread asks for as it starts (:data:`POLICY_PRIORITY` on the robot's
            clock), or None for the normal scheduler. Refused, it runs on at normal priority and says so once.

    Attributes:
        steps: Steps finished. ``errors``: steps whose policy raised (the loop treats them as a failed step).
        error: The exception of the newest step, if it raised.
    """

    def __init__(self, policy: Any, *, name: str = "masq-policy", priority: int | None = None) -> None:
        c = policy.contract
        self.policy = policy
        self.priority = priority
        self.contract = c
        self._obs = np.zeros((c.num_agents, c.obs_dim), np.float32)
        self._out = np.zeros((c.num_agents, c.act_dim), np.float32)
        # Job numbers: the control thread writes _job (and _reset with it), the thread writes _done once _out holds
        # that job's actions. A job is in flight while they differ; only then does the thread touch _obs or _out.
        self._job = 0
        self._done = 0
        self._taken = 0
        self._reset = False
        self.error: BaseException | None = None
        self.steps = 0
        self.errors = 0
        self._times = np.zeros(STEP_TIMES_KEPT)
        # The hand-over is a lock the thread waits to acquire and the control thread releases, one C call; an Event's
        # set() is a dozen lines of Python under its condition. It is held except between a release and the thread's
        # next acquire, and each job is one release (submit needs the step before it done), so it is always held
        # when submit releases it.
        self._go = threading.Lock()
        self._go.acquire()
        self._finished = threading.Event()
        self._closing = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    # ---- the control thread's side ---------------------------------------------------------------------------------
    def start(self) -> PolicyThread:
        """Start the thread (idle until the first :meth:`submit`)."""
        self._thread.start()
        return self

    @property
    def busy(self) -> bool:
        """True while a step is in flight."""
        return self._job != self._done

    @property
    def pending(self) -> bool:
        """True from :meth:`submit` until its actions are taken by :meth:`poll` (or dropped by :meth:`discard`)."""
        return self._job != self._taken

    def submit(self, obs: np.ndarray, *, reset: bool = False) -> None:
        """Hand over one observation (copied); ``reset`` first forgets the policy's hidden state.

        Raises:
            RuntimeError: a step is still in flight (check :attr:`busy` first).
        """
        if self._job != self._done:
            raise RuntimeError("a policy step is still in flight")
        np.copyto(self._obs, obs)
        self._reset = reset
        self._job += 1
        self._go.release()

    def poll(self) -> np.ndarray | None:
        """The newest submitted step's actions once it is done (an internal buffer, valid until the next
        :meth:`submit`), once; None while it runs or when there is nothing to take. A step whose policy raised gives
        actions of NaN, which the loop treats as a failed step."""
        done = self._done
        if done == self._taken or done != self._job:
            return None
        self._taken = done
        return self._out

    def discard(self) -> None:
        """Drop the step in flight, if any: its actions will not be given by :meth:`poll`."""
        self._taken = self._job

    def wait(self, timeout_s: float) -> bool:
        """Block until no step is in flight, at most ``timeout_s`` (only on a simulated clock). True when idle."""
        deadline = time.monotonic() + timeout_s
        while self._job != self._done:
            # Cleared, then the job looked at again, so a step that ended in between is not waited for.
            self._finished.clear()
            if self._job == self._done:
                break
            if not self._finished.wait(max(0.0, deadline - time.monotonic())):
                return self._job == self._done
        return True

    def step_times_us(self) -> np.ndarray:
        """Wall time of each kept step on the thread, from the hand-over seen to the actions written (us)."""
        n = min(self.steps, STEP_TIMES_KEPT)
        return self._times[:n] * 1e6

    def step_stats(self) -> dict[str, float]:
        """p50, p99 and max of :meth:`step_times_us` (us, one decimal); empty before the first step."""
        us = self.step_times_us()
        if not us.size:
            return {}
        p50, p99 = np.percentile(us, [50, 99])
        return {"p50": round(float(p50), 1), "p99": round(float(p99), 1), "max": round(float(us.max()), 1)}

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the thread once its current step (if any) is done."""
        self._closing = True
        if self._go.locked():  # only the control thread releases it, so it is still held when it is seen held
            self._go.release()
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    # ---- the thread -----------------------------------------------------------------------------------------------
    def _run(self) -> None:
        if self.priority is not None:
            set_realtime(self.priority)  # what is refused is logged
        while True:
            self._go.acquire()  # a close that found it released (a step handed over, not picked up) leaves it so
            if self._closing:
                return
            job = self._job
            if job == self._done:
                continue
            t0 = time.perf_counter()
            try:
                if self._reset:
                    self.policy.reset()
                np.copyto(self._out, self.policy.step(self._obs))
                self.error = None
            except Exception as exc:  # a failed step is the loop's to act on (it damps), not this thread's end
                self.errors += 1
                self.error = exc
                self._out.fill(np.nan)
                log.error("policy step failed: %s: %s", exc.__class__.__name__, exc)
            self._times[self.steps % STEP_TIMES_KEPT] = time.perf_counter() - t0
            self.steps += 1
            self._done = job
            self._finished.set()
