//! The library's numerical parts against the paper, ground truth and independent
//! implementations: the cluster algorithm, the alert state machine and the trend statistics. One
//! test binary with a module per part.

mod common;

mod alert_rules;
mod cluster;
mod trend_fixtures;
