"""Evaluation: PMD metrics, baselines, tables (numpy; reads stages through hmc_usd.usd)."""
