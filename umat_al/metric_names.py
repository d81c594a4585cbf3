"""The names of the accuracy metrics: the one vocabulary of every output (`umat-al evaluate`,
Round.metrics, report.json, the experiment, the benches).

Apart from `umat_al.metrics`, which computes them, so that what reads stored metrics (the
reports, `round status`) needs no torch.
"""

#: table2's keys, in the paper's column order (ρ^S, ρ^R, L∠, L1^S, L1^R, L_BRDF).
TABLE2_KEYS = ("spec_rho", "rough_rho", "angular_deg", "spec_l1", "rough_l1", "l_brdf")
#: The metrics the trivial predictor is measured on (the trivial_* keys); its ρ are left out: a
#: constant map has no rank correlation.
TRIVIAL_KEYS = ("l_brdf", "angular_deg", "rough_l1", "spec_l1")
#: The metrics whose skill over the trivial predictor every evaluation reports (skill_* keys),
#: and how people call them.
SKILL_LABELS = {"l_brdf": "L_BRDF", "angular_deg": "angular error"}
