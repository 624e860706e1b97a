"""The parity bound every exported or imported policy is held to: ``|a - b| <= atol + rtol * |b|``.

b is the reference side (torch, or the source file a policy was imported from), a the file masq-deploy wrote, run by
onnxruntime as the robot runs it. The absolute term covers values near zero, the relative one float32 rounding in
large outputs; both figures are reported.
"""

from __future__ import annotations

import dataclasses

import numpy as np

#: Parity tolerances: float32 rounding in a 128-wide, 2-layer recurrent actor whose actions reach about 100 stays
#: inside them, one weight off by 0.1 % does not (docs/results/parity_margin.md measures both).
ATOL = 5e-5
RTOL = 1e-4


@dataclasses.dataclass
class Agreement:
    """How far two sides of a parity rollout are apart, against ``|a - b| <= atol + rtol * |b|``."""

    atol: float
    rtol: float
    #: Largest |a - b|.
    max_abs: float = 0.0
    #: Largest |a - b| relative to the size of the values it sits among: over each step's tensor,
    #: max |a - b| / max |b| (0 for a tensor of zeros).
    max_rel: float = 0.0
    #: Largest |a - b| / (atol + rtol |b|): at most 1 when every value agrees.
    worst: float = 0.0
    finite: bool = True

    def add(self, ref: np.ndarray, got: np.ndarray) -> float:
        """Take one step's values (ref: the reference side); returns that step's largest |a - b|."""
        ref = np.asarray(ref, np.float64)
        got = np.asarray(got, np.float64)
        if not (np.isfinite(ref).all() and np.isfinite(got).all()):
            self.finite = False
            return float("nan")
        if ref.size == 0:
            return 0.0
        diff = np.abs(ref - got)
        mag = np.abs(ref)
        self.max_abs = max(self.max_abs, float(diff.max()))
        if mag.max() > 0.0:
            self.max_rel = max(self.max_rel, float(diff.max() / mag.max()))
        self.worst = max(self.worst, float((diff / (self.atol + self.rtol * mag)).max()))
        return float(diff.max())

    @property
    def ok(self) -> bool:
        """Every value finite and within the bound."""
        return self.finite and self.worst <= 1.0

    def why(self) -> str:
        """Why the rollout failed, in words."""
        if not self.finite:
            return "outputs are not finite (NaN or inf)"
        return (f"max abs error {self.max_abs:.3g}, max rel error {self.max_rel:.3g} exceed atol {self.atol:g} + "
                f"rtol {self.rtol:g} * |value| ({self.worst:.3g} times the bound)")
