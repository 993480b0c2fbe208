//! The store's tests: migrations, the ingest transaction, trends over epochs and the CLI that
//! reads them, on real SQLite files. One test binary with a module per part.

#[path = "../cli_support/mod.rs"]
mod cli_support;
mod store_support;

mod cli;
mod ingest;
mod migrations;
mod trend;
