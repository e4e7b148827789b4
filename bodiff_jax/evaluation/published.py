"""The published numbers of the BoDiffusion paper, printed beside ours for reference
(docs/REFERENCE.md section 11 gives their provenance: protocol 1 on real AMASS)."""

from __future__ import annotations

__all__ = ["PUBLISHED_NOTE", "PUBLISHED_SIZE", "PUBLISHED_SPEED", "PUBLISHED_TABLE1",
           "PUBLISHED_TABLE2"]

PUBLISHED_TABLE1: dict[str, dict[str, float]] = {
    "BoDiffusion": {"jitter_km_s3": 0.49, "mpjve_cm_s": 14.39, "mpjpe_cm": 3.63,
                    "mpjre_deg": 2.70, "fid": 0.056},
    "AvatarPoser, single frames": {"jitter_km_s3": 1.53, "mpjve_cm_s": 28.23, "mpjpe_cm": 4.20,
                                   "mpjre_deg": 3.08, "fid": 0.075},
    "AvatarPoser, predicting sequences": {"jitter_km_s3": 2.02, "mpjve_cm_s": 65.22,
                                          "mpjpe_cm": 12.07, "mpjre_deg": 4.37, "fid": 0.107},
}
PUBLISHED_TABLE2: dict[int, dict[str, float]] = {  # window W -> metrics
    1: {"jitter_km_s3": 19.71, "mpjve_cm_s": 174.9, "mpjpe_cm": 4.77, "mpjre_deg": 3.13},
    21: {"jitter_km_s3": 0.53, "mpjve_cm_s": 16.09, "mpjpe_cm": 3.96, "mpjre_deg": 2.86},
    41: {"jitter_km_s3": 0.49, "mpjve_cm_s": 14.39, "mpjpe_cm": 3.63, "mpjre_deg": 2.70},
    81: {"jitter_km_s3": 0.46, "mpjve_cm_s": 13.69, "mpjpe_cm": 3.77, "mpjre_deg": 2.86},
}
PUBLISHED_SPEED = {"bodiffusion_forward_s": 0.021, "avatarposer_forward_s": 0.003,
                   "bodiffusion_50_steps_s": 1.046}  # paper A.3 (a GPU)
PUBLISHED_SIZE = {  # paper A.4 ("GFLOPs" there are multiply-accumulates per forward)
    "BoDiffusion (official DiT)": {"params_m": 21.94, "gmacs": 0.48},
    "AvatarPoser": {"params_m": 4.0, "gmacs": 0.16},
    "AvatarPoser-Large": {"params_m": 22.0, "gmacs": 0.91},
}
PUBLISHED_NOTE = ("published: protocol 1 on real AMASS (docs/REFERENCE.md section 11); ours: the data named "
                  "above, CPU-sized models trained for minutes unless stated. FID values use "
                  "different extractors and are not comparable.")
