"""Monte-Carlo robustness campaigns of helivs co-simulations, run on Dask (docs/campaign.md).

>>> from campaign import load_campaign, run_campaign      # doctest: +SKIP
>>> spec = load_campaign("campaigns/robustness.toml", runs=2, duration_s=5.0)
>>> run_campaign(spec, "runs/sample", workers=2)

``spec.task(variant, index)`` is the run's complete, reproducible description (scenario
document + sampled values) from (seed, index) alone.
"""
from .report import write_report
from .runner import run_campaign, run_one
from .spec import (
           CampaignError,
           CampaignSpec,
           Distribution,
           RunTask,
           Variant,
           build_campaign,
           load_campaign,
)

__all__ = ["CampaignError", "CampaignSpec", "Distribution", "RunTask", "Variant", "build_campaign",
           "load_campaign", "run_campaign", "run_one", "write_report"]
