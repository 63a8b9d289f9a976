"""The rate controller's rules, hand-computed, and the sender session that feeds it."""

from __future__ import annotations

import pytest

from shared.protocol import rtcp
from shared.protocol.ratecontrol import RateConfig, RateController
from shared.protocol.session import SenderConfig, SenderSession
from shared.protocol.stats import ntp_from_unix, ntp_middle

KEY = bytes(range(32))


def test_high_loss_multiplies_down_then_pauses() -> None:
    ctl = RateController(RateConfig(min_bps=100e3, max_bps=4e6))
    assert ctl.target_bps == 4e6  # starts at the maximum
    # 25 % loss: 4 Mbit/s * (1 - 0.125) = 3.5 Mbit/s
    assert ctl.update(64 / 256, now=10.0) == pytest.approx(3.5e6)
    assert ctl.state == "decrease-loss"
    # 0.2 s later the same congestion: paused (hold_s 0.5), no second cut, no increase
    assert ctl.update(0.30, now=10.2) == pytest.approx(3.5e6)
    assert ctl.state == "paused"
    assert ctl.update(0.0, now=10.4) == pytest.approx(3.5e6)
    # after the pause, 30 % loss: 3.5 * 0.85 = 2.975 Mbit/s
    assert ctl.update(0.30, now=10.6) == pytest.approx(2.975e6)
    assert ctl.decreases == 2


def test_low_loss_increases_per_second_not_per_report() -> None:
    ctl = RateController(RateConfig(min_bps=100e3, max_bps=4e6, start_bps=1e6))
    assert ctl.update(0.0, now=0.0) == pytest.approx(1e6)  # no interval yet: dt = 0
    assert ctl.update(0.01, now=1.0) == pytest.approx(1.08e6)  # 1 % < 2 %: 8 % a second
    # half a second: 1.08 * sqrt(1.08) = 1.12237
    assert ctl.update(0.0, now=1.5) == pytest.approx(1.08e6 * 1.08**0.5)
    # a 10 s gap in the reports counts as one second (max_step_s)
    assert ctl.update(0.0, now=11.5) == pytest.approx(1.08e6 * 1.08**1.5)
    assert ctl.increases == 3 and ctl.decreases == 0


def test_moderate_loss_holds() -> None:
    ctl = RateController(RateConfig(start_bps=2e6))
    ctl.update(0.0, now=0.0)
    for t in (0.25, 0.5, 0.75):  # 3 % and 9.8 %: the repair's business, not congestion's
        assert ctl.update(0.03 if t < 0.6 else 0.098, now=t) == 2e6
        assert ctl.state == "hold"


def test_bounds() -> None:
    ctl = RateController(RateConfig(min_bps=200e3, max_bps=1e6, start_bps=250e3))
    assert ctl.update(1.0, now=0.0) == 200e3  # 250k * 0.5 = 125k: the minimum
    ctl = RateController(RateConfig(min_bps=200e3, max_bps=1e6, start_bps=990e3))
    ctl.update(0.0, now=0.0)
    assert ctl.update(0.0, now=1.0) == 1e6  # 990k * 1.08 = 1.069 M: the maximum


def test_round_trip_growth_holds_then_decreases() -> None:
    ctl = RateController(RateConfig(start_bps=2e6))
    assert ctl.update(0.0, now=0.0, rtt_s=0.050) == 2e6  # the baseline
    assert ctl.min_rtt_s == 0.050
    # 40 ms more than the smallest: above rtt_hold_s (25 ms), below rtt_overuse_s: hold
    assert ctl.update(0.0, now=0.5, rtt_s=0.090) == 2e6
    assert ctl.state == "hold"
    # 60 ms more: overuse, 2 * 0.85 = 1.7 Mbit/s
    assert ctl.update(0.0, now=1.0, rtt_s=0.110) == pytest.approx(1.7e6)
    assert ctl.state == "decrease-delay"
    # the queue drained, the pause over: increase again from 1.7
    assert ctl.update(0.0, now=2.0, rtt_s=0.055) == pytest.approx(1.7e6 * 1.08)


def test_throughput_caps_an_increase_never_lowers() -> None:
    ctl = RateController(RateConfig(start_bps=1e6))
    ctl.update(0.0, now=0.0)
    # 1.5 * 0.7 M = 1.05 M < 1.08 M: the increase stops at 1.05 M
    assert ctl.update(0.0, now=1.0, throughput_bps=0.7e6) == pytest.approx(1.05e6)
    assert ctl.state == "capped"
    # 1.5 * 0.5 M = 0.75 M < 1.05 M: no increase, and no decrease either (loss does that)
    assert ctl.update(0.0, now=2.0, throughput_bps=0.5e6) == pytest.approx(1.05e6)


@pytest.mark.parametrize(
    "bad",
    [
        {"min_bps": 0.0},
        {"min_bps": 2e6, "max_bps": 1e6},
        {"start_bps": 5e6},
        {"low_loss": 0.2, "high_loss": 0.1},
        {"increase_per_s": 0.9},
        {"delay_decrease": 1.0},
        {"rtt_hold_s": 0.2, "rtt_overuse_s": 0.1},
    ],
)
def test_config_checked(bad: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        RateConfig(**bad)


def _rr(tx: SenderSession, fraction: int, highest: int, lsr: int = 0, dlsr: int = 0) -> bytes:
    block = rtcp.ReportBlock(tx.ssrcs.media, fraction, 0, highest, 0, lsr, dlsr)
    return rtcp.serialize_compound([rtcp.ReceiverReport(tx.ssrcs.feedback, [block])])


def test_sender_session_feeds_its_controller() -> None:
    t0 = 1_800_000_000.0
    tx = SenderSession(KEY, SenderConfig(srtp=False, fec="off"), t0)
    ctl = tx.rate = RateController(RateConfig(start_bps=2e6, max_bps=4e6))
    sent = 0
    for i in range(10):  # 10 frames of 10 kB: ~9 packets each
        sent += sum(len(d) for d in tx.send_frame(bytes(10_000), i == 0, t0 + i / 30))
    # an SR at t0 + 0.3, answered 0.1 s later after a DLSR of 0.05 s: RTT 0.05 s
    sr_at = t0 + 0.3
    lsr = ntp_middle(ntp_from_unix(sr_at))
    tx.on_rtcp(_rr(tx, 0, 100, lsr, int(0.05 * 65536)), sr_at + 0.1)
    assert ctl.reports == 1 and ctl.min_rtt_s == pytest.approx(0.05, abs=1e-3)
    # 51/256 = 19.9 % lost: 2 M * (1 - 0.0996) = 1.8008 M
    tx.on_rtcp(_rr(tx, 51, 110), sr_at + 0.35)
    assert ctl.target_bps == pytest.approx(2e6 * (1 - 0.5 * 51 / 256))
    # a report of no new packets (the same highest sequence) is no interval: not counted
    tx.on_rtcp(_rr(tx, 51, 110), sr_at + 0.9)
    assert ctl.reports == 2
    assert tx.stats()["rate"]["decreases"] == 1
    assert sent > 90_000


def test_sender_throughput_estimate() -> None:
    """The session hands the controller what it sent between two reports, less the loss."""
    seen: list[float | None] = []

    class Spy(RateController):
        def update(self, fraction_lost: float, now: float, rtt_s: float | None = None,
                   throughput_bps: float | None = None) -> float:  # fmt: skip
            seen.append(throughput_bps)
            return super().update(fraction_lost, now, rtt_s, throughput_bps)

    t0 = 1_800_000_000.0
    tx = SenderSession(KEY, SenderConfig(srtp=False, fec="off"), t0)
    tx.rate = Spy()
    tx.on_rtcp(_rr(tx, 0, 1), t0)
    wire = sum(len(d) for d in tx.send_frame(bytes(50_000), True, t0 + 0.1))
    tx.on_rtcp(_rr(tx, 64, 2), t0 + 0.5)  # 25 % lost of what went out in 0.5 s
    assert seen[0] is None
    assert seen[1] == pytest.approx(wire * 8 / 0.5 * 0.75)


def test_decrease_from_what_the_encoder_sends() -> None:
    """A target of 4 M the encoder fills only to 1 M: a decrease starts from the 1 M."""
    ctl = RateController(RateConfig(max_bps=4e6))
    ctl.note_sending(1e6)
    # 20 % loss: 1 M * 0.9 = 0.9 M, not 4 M * 0.9 = 3.6 M
    assert ctl.update(0.2, now=0.0) == pytest.approx(0.9e6)
    ctl.note_sending(0.9e6)
    # increases stop at 1.5 x what it sends: 0.9 * 1.08 = 0.972 M < 1.35 M, then capped
    assert ctl.update(0.0, now=1.0) == pytest.approx(0.972e6)
    ctl.note_sending(0.6e6)  # cheaper pictures: 1.5 * 0.6 = 0.9 M < 0.972 M: held
    assert ctl.update(0.0, now=2.0) == pytest.approx(0.972e6)
    assert ctl.state == "capped"
    ctl.note_sending(None)  # not known: the plain rule
    assert ctl.update(0.0, now=3.0) == pytest.approx(0.972e6 * 1.08)
