"""The seed paper's fixed facts: the plant, the design constants and its published numbers, defined once.

Everything the CLI, the README, the tests and the benchmarks compare against comes from this module.
"""

from __future__ import annotations

from dataclasses import dataclass

# Plant of eq. 1: Y(s)/U(s) = 1.5 / (s^2 + 0.5 s + 1.5), highest power first.
PLANT_NUM = (1.5,)
PLANT_DEN = (1.0, 0.5, 1.5)

# Section 4: sampling period h = 330 ms (rule of thumb w_n h in [0.2, 0.6], upper end).
H_S = 0.33

# Section 3.2: closed-loop and observer polynomial specifications.
WM_RAD_S = 1.8
ZM = 0.7
WO_RAD_S = 3.6
ZO = 0.7

# Section 4: forgetting factor of the recursive least squares identifier.
FORGETTING = 0.99

# Section 5: experiment timing.
DURATION_S = 40.0
REFERENCE_EDGES_S = (15.0, 25.0)
ISE_WINDOW_S = (13.0, 38.0)

DELAY_NAMES = ("ref", "rd75", "rd100", "norm", "gam", "invgam")


@dataclass(frozen=True)
class PublishedRow:
    """One delay condition as the paper reports it (both tables are labelled 'Table 1' in the paper)."""

    delay: str
    mean_ms: float | None  # first Table 1 (delay statistics); the paper gives none for ref
    std_s: float | None
    ise_model1: float  # second Table 1 (ISE for h = 330 ms)
    ise_model2: float
    improvement_pct: float


PUBLISHED = {
    row.delay: row
    for row in (
        PublishedRow("ref", None, None, 6.24, 6.24, 0.0),
        PublishedRow("rd75", 125.0, 0.07, 7.93, 7.66, 16.2),
        PublishedRow("rd100", 166.0, 0.09, 8.53, 8.11, 18.5),
        PublishedRow("norm", 165.0, 0.04, 7.75, 7.52, 15.3),
        PublishedRow("gam", 59.0, 0.06, 6.63, 6.57, 16.7),
        PublishedRow("invgam", 251.0, 0.04, 8.33, 7.95, 18.4),
    )
}
