//! Trend statistics over epochs (Theil–Sen, Mann–Kendall, OLS). Not implemented yet.
