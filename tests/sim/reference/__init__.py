"""Independent reference implementation of the NAVSIM PDM score, for tests only.

Per-trajectory numpy / shapely / scipy code written straight from
/work/shared/spec/SCORER.md; it never imports ``idol_rl.sim`` so that the batched scorer can
be checked against a second, independent reading of the spec. ``pdm_closed`` transcribes
NAVSIM's PDM-Closed generator itself (its IDM quirks included), one path at a time.
"""

from tests.sim.reference.scorer import aggregate, score_reference, score_reference_human_filtered, simulate_reference

__all__ = ["aggregate", "score_reference", "score_reference_human_filtered", "simulate_reference"]
