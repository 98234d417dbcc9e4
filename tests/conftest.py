"""Test-suite settings shared by every folder."""

import os

from hypothesis import HealthCheck, settings

# CI must be reproducible: derandomised hypothesis there (a fixed example sequence), random
# exploration on developers' machines where a new failing example is a finding.
settings.register_profile(
    "ci", derandomize=True, print_blob=True, suppress_health_check=[HealthCheck.too_slow]
)
if os.environ.get("CI"):
    settings.load_profile("ci")
