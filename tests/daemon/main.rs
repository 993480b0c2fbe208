//! The daemon's tests, through the real `damwatch run` binary (and the commands that read what it
//! stored), each on its own temporary site. One test binary with a module per behaviour: a test
//! binary links the whole library, so one binary instead of thirty-odd saves most of the build.

mod daemon_support;

mod backup_stale;
mod cli;
mod complete;
mod control;
mod disk;
mod drop_folder;
mod drop_missing;
mod fallback;
mod files;
mod filing;
mod heartbeat;
mod implausible;
mod interrupted;
mod late;
mod notify_down;
mod overdue;
mod redrop;
mod reference;
mod retired;
mod rewrite;
mod runs;
mod set_aside;
mod signals;
mod smtp;
mod status_check;
mod store_backup;
mod tls;
mod tmpdir;
mod turns;
mod unreadable;
mod unusable;
mod wall;
mod watchdog;
