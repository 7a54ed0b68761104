"""The fusion strategies: one registry entry each, and their names.

:data:`STRATEGY_KINDS` is the list of strategies. An entry says how its name is written
(``NF``, ``B-<n>``, ``wpnp[-<n>]``), how stage 2 selects an instance's candidates for it
(:mod:`e2e_segpose.fusion.selection`: the ``n`` most confident per keypoint, the cell nearest the
instance's centre, or the candidate nearest the ground truth) and whether the strategy dispatch
(:mod:`e2e_segpose.estimate`) refines its RANSAC-EPnP poses with the weighted PnP
(:mod:`e2e_segpose.wpnp`), weighing the candidates by confidence or, for ``wpnp-oracle``, by
their true errors (the weighting's upper bound). :func:`parse_strategy`, the commands' ``--help``
(:data:`STRATEGY_FORMS`), stage 2 and the dispatch all read it. This module imports neither torch
nor NumPy, so the command line can list the strategies without loading them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

__all__ = ["StrategyKind", "STRATEGY_KINDS", "STRATEGY_FORMS", "Strategy", "parse_strategy"]


@dataclass(frozen=True)
class StrategyKind:
    """One fusion strategy of the registry.

    Attributes:
        kind: its name (``"B"`` for ``B-<n>``), as :attr:`Strategy.kind` holds it.
        selection: how stage 2 chooses an instance's candidates: ``"confident"`` (per keypoint
            the ``n`` most confident above ``FusionConfig.conf_threshold``), ``"nearest"`` (all
            keypoints of the cell nearest the centroid of the instance's cells) or ``"oracle"``
            (per keypoint the candidate nearest the ground-truth projection; needs the ground truth).
        form: how ``--help`` and the error messages write it.
        numbered: its name takes ``-<n>``, the candidates per keypoint (n >= 1).
        default_n: ``n`` when the name has no ``-<n>`` (None: the number is required; not
            numbered: 1).
        refined: its RANSAC-EPnP poses are refined by the weighted PnP over every candidate
            (:func:`e2e_segpose.wpnp.refine_estimates`).
        truth_weights: the refinement weighs each candidate by its distance from the ground-truth
            projection of its keypoint instead of its confidence (:func:`e2e_segpose.wpnp.truth_weights`;
            needs the ground truth): how far better weights alone could take ``wpnp``.
    """

    kind: str
    selection: Literal["confident", "nearest", "oracle"]
    form: str
    numbered: bool = False
    default_n: int | None = None
    refined: bool = False
    truth_weights: bool = False

    @property
    def needs_ground_truth(self) -> bool:
        """Whether it reads the ground truth (its selection, ``oracle``, or its weights, ``wpnp-oracle``)."""
        return self.selection == "oracle" or self.truth_weights

    def name(self, n: int) -> str:
        """The canonical name with ``n`` candidates per keypoint (``B-10``, ``wpnp``, ``wpnp-5``, ``NF``)."""
        if not self.numbered or n == self.default_n:
            return self.kind
        return f"{self.kind}-{n}"

    def parse(self, name: str) -> int | None:
        """``n`` of the lower-case ``name`` when it names this strategy, else None."""
        if not self.numbered:
            return 1 if name == self.kind.lower() else None
        number = "-(\\d+)" if self.default_n is None else "(?:-(\\d+))?"
        match = re.fullmatch(re.escape(self.kind.lower()) + number, name)
        if match is None:
            return None
        n = int(match.group(1)) if match.group(1) is not None else self.default_n
        return n if n is not None and n >= 1 else None


STRATEGY_KINDS: dict[str, StrategyKind] = {
    entry.kind: entry
    for entry in (
        StrategyKind("NF", "nearest", "NF"),
        StrategyKind("HC", "confident", "HC"),
        StrategyKind("B", "confident", "B-<n> (n >= 1, e.g. B-10)", numbered=True),
        StrategyKind("oracle", "oracle", "oracle"),
        StrategyKind("wpnp", "confident", "wpnp or wpnp-<n>", numbered=True, default_n=10, refined=True),
        StrategyKind(
            "wpnp-oracle",
            "confident",
            "wpnp-oracle or wpnp-oracle-<n>",
            numbered=True,
            default_n=10,
            refined=True,
            truth_weights=True,
        ),
    )
}
"""The fusion strategies, by :attr:`StrategyKind.kind`; a new strategy is one entry here."""

STRATEGY_FORMS = ", ".join(entry.form for entry in STRATEGY_KINDS.values()) + " (case-insensitive)"
"""The strategy names :func:`parse_strategy` accepts, as the commands' ``--help`` lists them."""


@dataclass(frozen=True)
class Strategy:
    """A candidate-selection strategy.

    Attributes:
        kind: a key of :data:`STRATEGY_KINDS`: ``"NF"`` (no fusion), ``"HC"`` (highest
            confidence), ``"B"`` (n most confident), ``"oracle"`` (closest to the ground truth) or
            ``"wpnp"`` (``B-n`` RANSAC-EPnP, then the weighted PnP over all the instance's
            candidates; :mod:`e2e_segpose.wpnp`) or ``"wpnp-oracle"`` (the same with weights
            from the true keypoint errors).
        n: candidates per keypoint for ``"B"`` and the ``"wpnp"`` start (1 for the others).
    """

    kind: str
    n: int = 1

    @property
    def spec(self) -> StrategyKind:
        """Its registry entry."""
        return STRATEGY_KINDS[self.kind]

    def __str__(self) -> str:
        return self.spec.name(self.n)


def parse_strategy(strategy: str | Strategy) -> Strategy:
    """Parse ``"NF"``, ``"HC"``, ``"B-10"``, ``"b-5"``, ``"oracle"``, ``"wpnp"``, ``"wpnp-5"``, ``"wpnp-oracle"``
    (case-insensitive).

    Raises:
        ValueError: for any other name, listing the valid forms.
    """
    if isinstance(strategy, Strategy):
        return strategy
    name = str(strategy).strip().lower()
    for entry in STRATEGY_KINDS.values():
        n = entry.parse(name)
        if n is not None:
            return Strategy(entry.kind, n)
    raise ValueError(f"unknown fusion strategy {strategy!r}; valid forms: {STRATEGY_FORMS}")
