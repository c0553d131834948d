"""``GET /metrics``: the loop's status as Prometheus metrics (text format, ``prometheus-client``).

The UI process already holds the latest status the loop published (``ServerCore.cache``); on each
scrape a custom collector turns it into metric families. Nothing is kept between scrapes and nothing
reaches the loop: the route only reads, needs no token, and costs the loop nothing (the counters it
reads are kept by :mod:`iiwa_comanip.runtime.metrics` and published with the status).

======================================== ========= =====================================================
``iiwa_comanip_loop_lateness_seconds``   histogram tick lateness (``status["metrics"]["lateness"]``)
``iiwa_comanip_loop_overruns_total``     counter   late ticks (``status["loop"]["overruns"]``)
``iiwa_comanip_loop_skipped_ticks_total`` counter  ticks skipped (``status["loop"]["skipped"]``)
``iiwa_comanip_faults_total{code}``      counter   faults latched, by fault code
``iiwa_comanip_fault_active{code}``      gauge     1 while that fault is latched
``iiwa_comanip_input_total{input,counter}`` counter every input's counters (``status["inputs"]``:
                                                   received, accepted and each reject reason)
``iiwa_comanip_drive_state{wheel,state}`` stateset CiA 402 state of each wheel drive
``iiwa_comanip_drives_enabled``          gauge     1 when all four drives are in OPERATION ENABLED
``iiwa_comanip_controller_state{state}`` stateset  IDLE / COMANIPULATING / ... / FAULT
``iiwa_comanip_healthy``                 gauge     the status' ``healthy`` (0 when the record fails too)
``iiwa_comanip_record_dropped_total``    counter   cycles / rows the recorder dropped
``iiwa_comanip_status_age_seconds``      gauge     time since the UI process got the last status
======================================== ========= =====================================================
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Iterator
from typing import Any

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import (
    CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric, StateSetMetricFamily)
from prometheus_client.exposition import CONTENT_TYPE_LATEST

__all__ = ["CONTENT_TYPE_LATEST", "StatusCollector", "render_metrics"]

CONTROLLER_STATES = ("IDLE", "COMANIPULATING", "ARRIVED", "CANCELLED", "FAULT", "TEACHING")
DRIVE_STATES = ("NOT_READY_TO_SWITCH_ON", "SWITCH_ON_DISABLED", "READY_TO_SWITCH_ON", "SWITCHED_ON",
                "OPERATION_ENABLED", "QUICK_STOP_ACTIVE", "FAULT_REACTION_ACTIVE", "FAULT", "UNKNOWN")
WHEELS = ("FL", "FR", "RR", "RL")


def _num(v: Any) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def _dict(v: Any) -> dict[str, Any]:
    """``v`` if it is a dict, else ``{}`` (a status from another version may lack or reshape a key)."""
    return v if isinstance(v, dict) else {}


class StatusCollector:
    """A ``prometheus_client`` collector over ``get_status() -> (status dict | None, received_monotonic_s)``."""

    def __init__(self, get_status: Callable[[], tuple[dict[str, Any] | None, float]],
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.get_status = get_status
        self.clock = clock

    def collect(self) -> Iterator[Metric]:
        st, received_s = self.get_status()
        up = GaugeMetricFamily("iiwa_comanip_status_available", "1 once the control loop has published a status")
        up.add_metric([], 1.0 if st is not None else 0.0)
        yield up
        if st is None:
            return
        age = GaugeMetricFamily("iiwa_comanip_status_age_seconds", "time since the last status from the loop")
        age.add_metric([], max(0.0, self.clock() - received_s))
        yield age
        yield from self._loop(st)
        yield from self._faults(st)
        yield from self._inputs(st)
        yield from self._drives(st)
        state = st.get("state")
        if isinstance(state, str):
            ss = StateSetMetricFamily("iiwa_comanip_controller_state", "the controller's state")
            ss.add_metric([], {s: s == state for s in CONTROLLER_STATES})
            yield ss
        healthy = st.get("healthy")
        if isinstance(healthy, bool):
            g = GaugeMetricFamily("iiwa_comanip_healthy", "1 while inputs, drives and the run's record are fine")
            g.add_metric([], 1.0 if healthy else 0.0)
            yield g
        rec = st.get("recorder")
        if isinstance(rec, dict) and _num(rec.get("dropped")) is not None:
            c = CounterMetricFamily("iiwa_comanip_record_dropped", "cycles and trace rows the recorder dropped")
            c.add_metric([], float(rec["dropped"]))
            yield c

    def _loop(self, st: dict[str, Any]) -> Iterator[Metric]:
        loop = _dict(st.get("loop"))
        for key, name, doc in (("overruns", "iiwa_comanip_loop_overruns", "ticks that ran late"),
                               ("skipped", "iiwa_comanip_loop_skipped_ticks", "ticks skipped (the loop was late "
                                                                                 "by more than a period)")):
            v = _num(loop.get(key))
            if v is not None:
                c = CounterMetricFamily(name, doc)
                c.add_metric([], v)
                yield c
        hist = _dict(_dict(st.get("metrics")).get("lateness"))
        bounds, counts = hist.get("le_us"), hist.get("counts")
        if isinstance(bounds, list) and isinstance(counts, list):
            ok = all(_num(v) is not None for v in bounds + counts) and _num(hist.get("sum_us")) is not None
            if ok and len(counts) == len(bounds) + 1:
                buckets = [(repr(float(b) / 1e6), float(c)) for b, c in zip(bounds, counts)]
                buckets.append(("+Inf", float(counts[-1])))
                h = HistogramMetricFamily("iiwa_comanip_loop_lateness_seconds",
                                          "lateness of each tick after its scheduled time", unit="")
                h.add_metric([], buckets, sum_value=float(hist.get("sum_us", 0.0)) * 1e-6)
                yield h

    def _faults(self, st: dict[str, Any]) -> Iterator[Metric]:
        by_code = _dict(_dict(st.get("metrics")).get("faults_by_code"))
        c = CounterMetricFamily("iiwa_comanip_faults", "faults latched since the daemon started, by code",
                                labels=["code"])
        for code, n in sorted(by_code.items()):
            if _num(n) is not None:
                c.add_metric([str(code)], float(n))
        yield c
        active = GaugeMetricFamily("iiwa_comanip_fault_active", "1 while a fault with this code is latched",
                                   labels=["code"])
        faults = st.get("faults")
        for f in faults if isinstance(faults, list) else []:
            if isinstance(f, dict) and f.get("code"):
                active.add_metric([str(f["code"])], 1.0)
        yield active

    def _inputs(self, st: dict[str, Any]) -> Iterator[Metric]:
        inputs = st.get("inputs")
        c = CounterMetricFamily("iiwa_comanip_input", "counters of every input (datagrams received, accepted, "
                                "rejected by reason)", labels=["input", "counter"])
        if isinstance(inputs, dict):
            for name, counters in sorted(inputs.items()):
                if not isinstance(counters, dict):
                    continue
                for key, v in sorted(counters.items()):
                    if _num(v) is not None:
                        c.add_metric([str(name), str(key)], float(v))
        yield c

    def _drives(self, st: dict[str, Any]) -> Iterator[Metric]:
        drives = st.get("drives")
        if not isinstance(drives, dict):
            return
        states = drives.get("states")
        states = states if isinstance(states, list) else []
        ss = StateSetMetricFamily("iiwa_comanip_drive_state", "CiA 402 state of each wheel drive", labels=["wheel"])
        for wheel, state in zip(WHEELS, states):
            names = DRIVE_STATES if state in DRIVE_STATES else (*DRIVE_STATES, str(state))
            ss.add_metric([wheel], {s: s == state for s in names})
        yield ss
        if isinstance(drives.get("enabled"), bool):
            g = GaugeMetricFamily("iiwa_comanip_drives_enabled", "1 when every drive is in OPERATION ENABLED")
            g.add_metric([], 1.0 if drives["enabled"] else 0.0)
            yield g


def render_metrics(status_text: str | None, received_s: float, clock: Callable[[], float] = time.monotonic) -> bytes:
    """The Prometheus text exposition of one status (JSON text, or None before the first)."""
    st: dict[str, Any] | None = None
    if status_text is not None:
        try:
            obj = json.loads(status_text)
            st = obj if isinstance(obj, dict) else None
        except ValueError:
            st = None
    registry = CollectorRegistry(auto_describe=False)
    registry.register(StatusCollector(lambda: (st, received_s), clock))
    return generate_latest(registry)
