"""Test-only helpers: synthetic telemetry bags, readers for checking what the package writes."""
