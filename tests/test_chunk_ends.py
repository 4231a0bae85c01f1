"""Where the compiled loop's field chunks end: at the samples the event detection is known to act on.

A chunk runs on the schedule the detection gives if it sees nothing new; where the detection acts
on a sample the chunk computed, the samples after it are dropped and run again.  The detection's
acts that are known before it reads the sample (a hot-metal detector switching on the true strip,
its delivery due, a tail's set-up transit ending: ``EventDetector.next_known``) end the chunk
there, so on ``tail-out`` (a tail seen by F2's hot-metal detector, the stand emptied by the set-up
transit) no chunk drops more than the one sample where the detection acts.
"""
from __future__ import annotations

import numpy as np
from vibctl.loop.events import EventDetector
from vibctl.loop.scenarios import get_scenario
from vibctl.loop.simulate import simulate
from vibctl.registry import make_controller


def test_tail_out_chunks_end_where_the_detection_acts(mill_model):
    ctrl, est = make_controller("lqr-drive+ekf")
    # the path under test forced: F2-F3's tension reading out through the tail's passage, so no slack
    # span can end the tail before F2's set-up transit does (F2 rolling without back tension, the
    # emptying roll slackens the span about 14 ms before the strip end leaves its gap)
    r = simulate(mill_model, get_scenario("tail-out"), ctrl, est, conditions="field", loop="compiled",
                 sensors={"encoder_counts": 0}, faults=["dropout:F2-F3.tension@4.6+0.3"])
    assert r.solver["loop"] == "compiled"
    sources = {(e["event"], e["source"]) for e in r.detections}
    # the path under test: the tail seen by a hot-metal detector, the stand emptied by the transit
    assert ("tail_in", "hmd") in sources and ("tail_out", "transit") in sources
    n_samples = r.t.size - 1
    dropped = r.solver["loop_samples_computed"] - n_samples
    # each chunk drops at most the sample the detection acts on (a 250-sample chunk cut by an event
    # not known ahead drops up to 249); the count is exact, no tolerance
    assert 0 <= dropped <= r.solver["loop_chunks"], (dropped, r.solver["loop_chunks"])


def test_next_known_names_the_tail_ramps_end_and_a_detector_switching(mill_model):
    model = mill_model
    det = EventDetector(model, 1e-3)
    p = model.nominal_schedule.copy()
    p[det.i_load] = 1.0  # every stand holds the strip
    det.sense(2.0 * det.F_set, p)  # every load cell above its bite threshold
    gaps = [f"{g.name}.tension" for g in model.mill.gaps]
    det.update(0.0, np.full(len(gaps), np.nan), gaps, np.zeros(len(model.stands)))
    t = 1e-3 * np.arange(1, 401)
    P = np.repeat(p[:, None], t.size, axis=1)
    assert det.next_known(t, P) == t.size  # nothing due, no ramp, the strip unchanged
    # a tail in the first stand's roll gap since t = 0: its ramp ends after the set-up transit T_tail
    det.dir[0], det.lam0[0], det.t_edge[0] = -1, 1.0, 0.0
    k = det.next_known(t, P)
    assert k < t.size
    # the first sample where the detection's own ramp reaches zero (exact: the same operations)
    lam = np.maximum(0.0, 1.0 - t / det.T_tail[0])
    assert lam[k] <= 0.0 and (k == 0 or lam[k - 1] > 0.0)
    # the true strip leaving the second stand from sample 50: its hot-metal detector switches there
    P2 = P.copy()
    P2[det.i_load[1], 50:] = 0.5
    assert det.next_known(t, P2) == min(50, k)


def _counts_one_by_one(v, est, low, brk, half, lost, br):
    """The update's rule for a span's tension counts, one reading at a time (the reference)."""
    out = []
    for k, x in enumerate(v.tolist()):
        if not np.isfinite(x):
            continue
        est = est or x >= half
        low = low + 1 if (est and x < lost) else 0
        brk = brk + 1 if (est and x < br) else 0
        out.append((k, est, low, brk))
    return out


def test_span_counts_equal_the_update_one_reading_at_a_time():
    from vibctl.loop.events import span_counts

    rng = np.random.default_rng(7)
    for trial in range(200):
        n = int(rng.integers(0, 40))
        # readings around the thresholds (integers, so that equality with a threshold is hit too),
        # some not finite: every branch of the rule is taken
        v = rng.integers(0, 8, n).astype(float)
        v[rng.random(n) < 0.15] = np.nan
        v[rng.random(n) < 0.05] = np.inf
        est, low, brk = bool(rng.integers(0, 2)), int(rng.integers(0, 4)), int(rng.integers(0, 4))
        half, lost, br = 5.0, 3.0, 1.0
        ref = _counts_one_by_one(v, est, low, brk, half, lost, br)
        k, E, L, B = span_counts(v, est, low, brk, half, lost, br)
        # integers and booleans: equal exactly
        assert [(int(a), bool(b), int(c), int(d)) for a, b, c, d in zip(k, E, L, B)] == ref, trial
