#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The systemd watchdog through the real `damwatch run` binary: while the daemon works on an
//! epoch that takes longer than the watchdog interval, it keeps pinging (the work moves), so
//! systemd would not kill it half-way and then again on the same file after every restart.
//!
//! The test plays systemd: it binds the notification socket named in `NOTIFY_SOCKET`, sets
//! `WATCHDOG_USEC`, and records when each `WATCHDOG=1` arrives. The epoch is a dense scan of
//! the test wall as LAZ (about 6.7 M points; decoding them takes a second or more, several
//! watchdog intervals); the longest silence between two pings, from READY=1 until the epoch is
//! stored, must stay below the interval (systemd's kill condition). The test checks that the
//! epoch really took longer than the interval, or it would prove nothing.

use crate::daemon_support;

use std::os::unix::net::UnixDatagram;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use daemon_support::{Daemon, Site, SiteConfig, wall};
use damwatch::simulate::{SimFormat, write_epoch};

/// `WatchdogSec` of the test, microseconds: 0.5 s. The daemon checks every quarter of it
/// (125 ms), and a chunk of points is decoded in a few tens of milliseconds, so with the work
/// moving the silences are about 125 ms: a margin of four against scheduling delays.
const WATCHDOG_USEC: u64 = 500_000;

#[test]
fn a_long_epoch_keeps_the_watchdog_fed() {
    let test = "a_long_epoch_keeps_the_watchdog_fed";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let cfg = site.write_config(&SiteConfig::default());
    let sock_path = site.dir.path().join("notify.sock");
    let sock = UnixDatagram::bind(&sock_path).unwrap();
    sock.set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    let got: Arc<Mutex<Vec<(Instant, String)>>> = Arc::default();
    let done = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let listener = {
        let (got, done) = (got.clone(), done.clone());
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while !done.load(std::sync::atomic::Ordering::Relaxed) {
                if let Ok(n) = sock.recv(&mut buf) {
                    let text = String::from_utf8_lossy(&buf[..n]).to_string();
                    got.lock().unwrap().push((Instant::now(), text));
                }
            }
        })
    };
    let usec = WATCHDOG_USEC.to_string();
    let mut d = Daemon::start_with_env(
        &cfg,
        &site.dir.path().join("daemon.log"),
        &[
            ("NOTIFY_SOCKET", sock_path.to_str().unwrap()),
            ("WATCHDOG_USEC", &usec),
        ],
    );
    d.wait_for(Duration::from_secs(60), "reference not accepted", || {
        site.accepted() == 1
    });

    // Dense: 3 mm spacing instead of 5 cm, 280 times the points; LAZ, written under a
    // hidden name and renamed into place (a complete file appears at once).
    let mut dense = wall(1, &[]);
    dense.spacing_m = 0.003;
    let tmp = site.drop.join(".dense.laz.part");
    write_epoch(&dense, &tmp, SimFormat::Laz).unwrap();
    let dropped = Instant::now();
    std::fs::rename(&tmp, site.drop.join("2026-01-08T08-00.laz")).unwrap();
    d.wait_for(Duration::from_secs(300), "dense epoch not accepted", || {
        site.accepted() == 2
    });
    let stored = Instant::now();
    d.stop_ok();
    done.store(true, std::sync::atomic::Ordering::Relaxed);
    listener.join().unwrap();

    let got = got.lock().unwrap();
    let ready = got
        .iter()
        .find(|(_, m)| m.contains("READY=1"))
        .map(|(t, _)| *t)
        .expect("READY=1 was sent");
    let pings: Vec<Instant> = got
        .iter()
        .filter(|(t, m)| m.contains("WATCHDOG=1") && *t >= ready && *t <= stored)
        .map(|(t, _)| *t)
        .collect();
    let took = stored - dropped;
    // The case must be long enough to mean something: an epoch shorter than the interval
    // would pass without any ping during it.
    assert!(
        took > Duration::from_micros(WATCHDOG_USEC),
        "the dense epoch took only {took:?}; the test needs one longer than the watchdog interval"
    );
    let mut marks = vec![ready];
    marks.extend(&pings);
    marks.push(stored);
    let longest = marks.windows(2).map(|w| w[1] - w[0]).max().unwrap();
    println!(
        "{test}: the epoch took {took:?}, {} pings, longest silence {longest:?}",
        pings.len()
    );
    assert!(
        longest < Duration::from_micros(WATCHDOG_USEC),
        "{} pings in {took:?} of work; the longest silence was {longest:?}, longer than the \
         watchdog interval: systemd would have killed the daemon",
        pings.len()
    );
}
