"""Render statistics: what counts as a ray, and the most samples a pixel can take.

Stats are a ``Counter`` of integers per tile or render: ray counts by kind
(``RAY_KINDS``), work that is not rays (``volume_steps``, ``volume_density_evals``,
``volume_shadow_steps``, ``volume_shadow_evals``, ``texture_lookups``, ``bump_lookups``, ``splits``,
``progressive_rounds``, ``pixels``, ``wavefronts``) and stage entries
(``stage_*``).  ``volume_shadow_rays`` counts the shadow rays that also went
through the volume stage, a subset of ``shadow``.  The service, the CLI and the
bench all count rays with :func:`ray_count`.
"""

from __future__ import annotations

from typing import Mapping, Sequence

RAY_KINDS = ("camera", "shadow", "reflection", "refraction", "glossy", "translucent")


def ray_count(stats: Mapping[str, int]) -> int:
    """Return the rays traced (every kind in RAY_KINDS; volume steps and lookups are not rays)."""
    return int(sum(int(stats.get(k, 0)) for k in RAY_KINDS))


def max_samples_per_pixel(sampling) -> int:
    """Return the most camera samples one pixel can take under a scene's `sampling` settings."""
    if sampling.mode == "uniform":
        return int(sampling.spp)
    if sampling.mode == "progressive":
        return int(sampling.max_spp)
    return int(4 ** (sampling.max_depth + 1))


def first_pass_samples(sampling) -> int:
    """Return the camera samples one pixel takes in its first pass: spp (uniform), min_spp (progressive), 4
    (adaptive: one per quadrant); a batch's work is its pixels times this, wherever batches are planned."""
    if sampling.mode == "uniform":
        return int(sampling.spp)
    if sampling.mode == "progressive":
        return int(sampling.min_spp)
    return 4


def apportion(total: int, weights: Sequence[int]) -> list[int]:
    """Return integer shares of `total` proportional to `weights` that sum exactly to `total`.

    Largest remainder: each share is floor(total * w / W), and the units left over go to the
    largest remainders (ties to the first).  All-zero weights share equally.
    """
    w = [int(x) for x in weights]
    if not any(w):
        w = [1] * len(w)
    W = sum(w)
    shares = [total * x // W for x in w]
    left = total - sum(shares)
    if left:
        order = sorted(range(len(w)), key=lambda i: (-((total * w[i]) % W), i))
        for i in order[:left]:
            shares[i] += 1
    return shares
