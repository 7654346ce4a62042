"""The async mode's grace for a silent neighbour, and the telemetry resent after a cut, with a fake clock."""
from __future__ import annotations

import math

import pytest

from agent_runtime.agent.telemetry import Backlog
from agent_runtime.contract.run_options import RunOptions, faults_of
from agent_runtime.core.async_silence import DEFAULT_GRACE, SilenceWatch, grace_problems
from agent_runtime.core.errors import ConsensusError


def test_a_vanished_token_alone_is_no_departure_until_the_grace_of_silence_has_passed():
    w = SilenceWatch(10.0, [2, 3], now=0.0)
    w.heard(2, 1.0)
    w.heard(3, 1.0)
    w.token_gone(2, at=5.0)  # a cut: the lease ran out, 4 s after its last message
    assert w.expired(10.9) == [] and w.pending() == [2]
    assert w.expired(11.0) == [2]  # 10 s after its last message, not after the token went
    assert w.silent_for(2, 11.0) == 10.0
    assert 3 not in w.expired(100.0)  # silent as long, but its token is there: a slow neighbour, never departed


def test_a_message_or_the_token_coming_back_within_the_grace_was_only_delay():
    w = SilenceWatch(10.0, [2, 3], now=0.0)
    w.token_gone(2, at=4.0)
    w.token_gone(2, at=6.0)  # the same loss noticed twice counts once
    w.heard(2, 9.0)  # a newer message: alive after all
    assert w.expired(50.0) == [] and w.pending() == []
    w.token_gone(3, at=2.0)
    w.token_back(3)  # its token again, no message yet
    assert w.expired(50.0) == []
    s = w.summary(9.0)
    assert (s["token_losses"], s["came_back"], s["longest_s"], s["longest_of"]) == (2, 2, 9.0, 2)


def test_a_token_gone_while_messages_go_on_is_one_loss_and_one_return_and_never_a_departure():
    w = SilenceWatch(10.0, [5], now=0.0)
    for k in range(1, 20):  # the caller notices the same vanishing at every step; messages keep coming
        w.token_gone(5, at=0.5)
        w.heard(5, float(k))
        assert w.expired(float(k)) == []
    w.token_gone(5, at=0.5)
    assert w.expired(28.5) == [] and w.expired(29.0) == [5]  # 10 s after its last message (at 19 s)
    s = w.summary(20.0)
    assert (s["token_losses"], s["came_back"]) == (1, 1)
    w.token_back(5)
    w.token_gone(5, at=21.0)  # a second vanishing
    w.heard(5, 21.5)
    assert (w.token_losses, w.came_back) == (2, 2)


def test_the_longest_silence_counts_one_going_on_and_one_ended_by_a_departure():
    w = SilenceWatch(5.0, [1, 4], now=0.0)
    w.heard(1, 2.0)
    w.heard(1, 2.5)
    w.token_gone(4, at=0.5)
    assert w.summary(3.0)["longest_s"] == 3.0 and w.summary(3.0)["longest_of"] == 4  # still silent, token gone
    assert w.expired(5.0) == [4]
    w.forget(4, 7.0)  # departed at 7 s: 7 s of silence
    w.heard(1, 3.0)
    assert w.summary(8.0)["longest_s"] == 7.0 and w.summary(8.0)["longest_of"] == 4
    w.forget(1)  # finished: the quiet after its final message is no silence
    assert w.summary(100.0)["longest_s"] == 7.0 and w.pending() == []


@pytest.mark.parametrize("bad", [0, -1.0, math.inf, math.nan, "60", True])
def test_a_grace_that_is_not_a_positive_finite_number_is_refused_naming_the_option(bad):
    assert grace_problems(bad) and "silence-grace" in grace_problems(bad)[0] and repr(bad) in grace_problems(bad)[0]
    with pytest.raises(ValueError):
        SilenceWatch(bad, [1], 0.0)
    with pytest.raises(ConsensusError, match="--silence-grace"):
        faults_of(RunOptions(scenario="s.toml", run_id="r", silence_grace=bad))


def test_the_default_grace_outlasts_the_promised_20_s_cut_and_the_lease():
    assert grace_problems(DEFAULT_GRACE) == [] and DEFAULT_GRACE > 20.0 + 10.0
    assert RunOptions(scenario="s.toml", run_id="r").silence_grace == DEFAULT_GRACE


def test_the_backlog_resends_everything_kept_once_the_route_to_the_monitor_is_back():
    b = Backlog(keep=30.0)
    for t in range(0, 100, 10):  # a batch every 10 s, the monitor reachable: pruned to the last 30 s
        b.add(float(t), ("batch", t))
        assert b.resend_due(float(t), matching=True) == []
    b.add(100.0, ("batch", 100))  # a cut began at 95 s; the session does not know yet
    assert b.resend_due(100.0, matching=True) == []
    for t in (110, 120):  # the lease ran out: no route; nothing pruned while it lasts
        b.add(float(t), ("batch", t))
        assert b.resend_due(float(t), matching=False) == []
    b.add(200.0, ("batch", 200))
    again = b.resend_due(200.0, matching=True)  # the route is back: all kept, from 30 s before the last good put
    assert [f[1] for f in again] == [70, 80, 90, 100, 110, 120, 200]
    assert (b.resends, b.resent) == (1, 7)
    b.add(205.0, ("batch", 205))
    assert b.resend_due(205.0, matching=True) == []  # not pruned until the second resend
    b.add(210.0, ("batch", 210))
    second = b.resend_due(210.0, matching=True)  # `again` (10 s) later, once more: the first may have been misrouted
    assert [f[1] for f in second] == [70, 80, 90, 100, 110, 120, 200, 205, 210]
    assert (b.resends, b.resent) == (1, 16)
    b.add(215.0, ("batch", 215))
    assert b.resend_due(215.0, matching=True) == []  # still not pruned: one resend is left
    b.add(221.0, ("batch", 221))
    third = b.resend_due(221.0, matching=True)  # 20 s after the return, the last time
    assert [f[1] for f in third] == [70, 80, 90, 100, 110, 120, 200, 205, 210, 215, 221]
    assert (b.resends, b.resent) == (1, 27)
    b.add(230.0, ("batch", 230))
    assert b.resend_due(230.0, matching=True) == []  # then pruned as before, and no more resends
    assert [f[1] for _, f in b._kept] == [200, 205, 210, 215, 221, 230]
    assert b.resend_due(300.0, matching=True) == []


class _Batches:
    """A stand-in for TelemetryBuffer: one batch per row, its fields the step, re-encoded with a new number."""

    def __init__(self) -> None:
        self.seq = 0

    def add(self, k, s, v, final=False):
        self.last = (k,)
        return self.encode(self.last)

    def encode(self, fields):
        self.seq += 1
        return (self.seq, fields[0])


def test_a_stream_resends_the_rows_put_while_the_monitor_had_no_route_and_waits_for_it_at_the_end(caplog):
    from agent_runtime.agent.telemetry import TelemetryStream

    puts: list[tuple[int, int]] = []
    route = {"up": True, "looks": 0}

    def matched() -> bool:
        route["looks"] += 1
        return route["up"]

    stream = TelemetryStream(_Batches(), puts.append, matched, Backlog(keep=30.0), agent_id=7)
    stream.row(0, None, None)
    route["up"] = False  # a router link closed under load: the puts go nowhere, nothing fails
    stream.row(1, None, None)
    stream.row(2, None, None)
    assert [k for _, k in puts] == [0, 1, 2] and stream.lost_puts == 2
    assert "agent 7: no route to the monitor's telemetry subscriber at step 1" in caplog.text
    route["up"] = True
    stream.row(3, None, None)  # the route is back: everything kept goes again, under new numbers
    assert [k for _, k in puts] == [0, 1, 2, 3, 0, 1, 2, 3]
    assert [n for n, _ in puts] == list(range(1, 9)) and "route is back at step 3" in caplog.text
    # at the end, a route gone is waited for (bounded), then what is kept is resent
    route["up"], route["looks"] = False, 0
    stream.row(4, None, None)
    flips = iter([False, False, True])
    stream.matched = lambda: next(flips, True)
    del puts[:]
    stream.settle(timeout=5.0, k=4)
    assert [k for _, k in puts] == [0, 1, 2, 3, 4]
    # a route that never comes back costs the timeout and says what may be missing; no monitor: no wait
    stream.matched = lambda: False
    stream.settle(timeout=0.2, k=4)
    assert "no route to the monitor for" in caplog.text and "may be missing from the recording" in caplog.text
    quiet = TelemetryStream(_Batches(), puts.append, None, Backlog(keep=30.0), agent_id=8)
    quiet.row(0, None, None)
    quiet.settle(timeout=60.0, k=0)  # returns at once: nothing is expected to listen
    assert quiet.lost_puts == 0
