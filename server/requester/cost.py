"""What a study costs on a platform: pay, bonuses and the platform's fees, in cents.

Pure arithmetic, no I/O: the spend cap (:mod:`server.requester.ledger`) and the
rehearsal's estimate (``assistlab rehearse``) use the same functions, so the figure a
researcher is shown before the study is the figure the cap counts during it.

MTurk's fees (https://requester.mturk.com/pricing): 20% of every reward and bonus, plus
20% more of the reward (40% in all) on a HIT with 10 or more assignments; at least one
cent per assignment or bonus. Prolific's service fee is a rate on everything
participants are paid (``[prolific] fee_rate``). Amounts are rounded half up to a cent.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass
from decimal import ROUND_HALF_UP, Decimal
from typing import Any, Literal

__all__ = [
    "LARGE_HIT_ASSIGNMENTS",
    "MTURK_BONUS_FEE",
    "MTURK_LARGE_HIT_FEE",
    "MTURK_REWARD_FEE",
    "CostEstimate",
    "cents",
    "dollars",
    "estimate",
    "fee_cents",
    "mturk_bonus_fee_cents",
    "mturk_reward_fee_cents",
]

MTURK_REWARD_FEE = Decimal("0.20")
MTURK_LARGE_HIT_FEE = Decimal("0.40")
MTURK_BONUS_FEE = Decimal("0.20")
LARGE_HIT_ASSIGNMENTS = 10
MTURK_MIN_FEE_CENTS = 1

Platform = Literal["mturk", "prolific"]


def cents(usd: float | str | Decimal) -> int:
    """US dollars as whole cents, rounded half up (``1.005`` is 101: the decimal text, not
    the float's binary value, is what a researcher wrote)."""
    return int((Decimal(str(usd)) * 100).quantize(Decimal(1), rounding=ROUND_HALF_UP))


def dollars(amount_cents: int) -> str:
    """Cents as MTurk writes an amount: ``"1.50"``."""
    sign = "-" if amount_cents < 0 else ""
    whole, part = divmod(abs(amount_cents), 100)
    return f"{sign}{whole}.{part:02d}"


def _rate(amount_cents: int, rate: Decimal) -> int:
    return int((Decimal(amount_cents) * rate).quantize(Decimal(1), rounding=ROUND_HALF_UP))


def mturk_reward_fee_cents(reward_cents: int, assignments: int) -> int:
    """MTurk's fee on one assignment's reward of a HIT with ``assignments`` assignments."""
    rate = MTURK_LARGE_HIT_FEE if assignments >= LARGE_HIT_ASSIGNMENTS else MTURK_REWARD_FEE
    return max(MTURK_MIN_FEE_CENTS, _rate(reward_cents, rate)) if reward_cents > 0 else 0


def mturk_bonus_fee_cents(bonus_cents: int) -> int:
    """MTurk's fee on one bonus."""
    return max(MTURK_MIN_FEE_CENTS, _rate(bonus_cents, MTURK_BONUS_FEE)) if bonus_cents > 0 else 0


def fee_cents(
    platform: Platform,
    amount_cents: int,
    *,
    kind: Literal["reward", "bonus"],
    assignments: int = 1,
    prolific_fee_rate: float = 1 / 3,
) -> int:
    """The platform's fee on one payment of ``amount_cents``: a reward (of a HIT with
    ``assignments`` assignments, on MTurk) or a bonus."""
    if platform == "prolific":
        return _rate(amount_cents, Decimal(str(prolific_fee_rate))) if amount_cents > 0 else 0
    if kind == "reward":
        return mturk_reward_fee_cents(amount_cents, assignments)
    return mturk_bonus_fee_cents(amount_cents)


@dataclass(frozen=True)
class CostEstimate:
    """What ``participants`` participants cost: every figure in cents, and how it was
    reached (``fee_rate_reward``, ``fee_rate_bonus``) so a reader can redo the sum."""

    platform: str
    participants: int
    assignments_per_hit: int
    base_cents: int  # reward per participant
    base_total_cents: int  # rewards of all participants
    bonus_total_cents: int  # the bonuses, each rounded to a cent as paid
    bonus_mean_cents: float
    bonuses_paid: int  # participants with a bonus above 0
    reward_fee_cents: int
    bonus_fee_cents: int
    fee_total_cents: int
    total_cents: int  # base + bonuses + fees
    fee_rate_reward: float
    fee_rate_bonus: float

    def as_dict(self) -> dict[str, Any]:
        """The estimate as JSON-ready values, dollars beside the cents."""
        out: dict[str, Any] = asdict(self)
        for key in (
            "base",
            "base_total",
            "bonus_total",
            "reward_fee",
            "bonus_fee",
            "fee_total",
            "total",
        ):
            out[f"{key}_usd"] = round(out[f"{key}_cents"] / 100, 2)
        return out


def estimate(
    platform: Platform,
    *,
    base_usd: float,
    bonuses_usd: Iterable[float],
    assignments_per_hit: int = 9,
    prolific_fee_rate: float = 1 / 3,
) -> CostEstimate:
    """The cost of a study whose participants earn ``bonuses_usd`` (one per participant,
    0 for none) on top of ``base_usd`` each: on MTurk in HITs of ``assignments_per_hit``
    assignments (the reward fee doubles at 10), on Prolific at ``prolific_fee_rate``."""
    bonuses = [cents(b) for b in bonuses_usd]
    n = len(bonuses)
    base = cents(base_usd)
    kw: dict[str, Any] = {
        "assignments": assignments_per_hit,
        "prolific_fee_rate": prolific_fee_rate,
    }
    reward_fee = n * fee_cents(platform, base, kind="reward", **kw)
    bonus_fee = sum(fee_cents(platform, b, kind="bonus", **kw) for b in bonuses)
    if platform == "prolific":
        rate_reward = rate_bonus = float(prolific_fee_rate)
    else:
        large = assignments_per_hit >= LARGE_HIT_ASSIGNMENTS
        rate_reward = float(MTURK_LARGE_HIT_FEE if large else MTURK_REWARD_FEE)
        rate_bonus = float(MTURK_BONUS_FEE)
    return CostEstimate(
        platform=platform,
        participants=n,
        assignments_per_hit=assignments_per_hit,
        base_cents=base,
        base_total_cents=n * base,
        bonus_total_cents=sum(bonuses),
        bonus_mean_cents=sum(bonuses) / n if n else 0.0,
        bonuses_paid=sum(b > 0 for b in bonuses),
        reward_fee_cents=reward_fee,
        bonus_fee_cents=bonus_fee,
        fee_total_cents=reward_fee + bonus_fee,
        total_cents=n * base + sum(bonuses) + reward_fee + bonus_fee,
        fee_rate_reward=rate_reward,
        fee_rate_bonus=rate_bonus,
    )
