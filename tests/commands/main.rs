//! The commands a user runs, as the real binary: `analyze`, `demo`, the README's own commands,
//! the operators' commands, the installer, and delivery over a real SMTP conversation. One test
//! binary with a module per part.

#[path = "../cli_support/mod.rs"]
mod cli_support;
#[path = "../smtp_support/mod.rs"]
mod smtp_support;

mod analyze;
mod demo;
mod install;
mod ops;
mod readme;
mod smtp;
