#![allow(clippy::unwrap_used, clippy::expect_used)]
//! A drop folder the daemon cannot read any more (removed, renamed, a network mount gone):
//! scans dropped there are never seen, and no alarm can come from them, so the time-driven
//! checks raise `system:drop_unreadable` once two checks in a row found it, and resolve it
//! when it can be read again. The real binary, a real SQLite file, the file transport.

use crate::daemon_support;

use std::time::Duration;

use daemon_support::{Site, SiteConfig, eml_files, header, plain, wait_until, wall};

#[test]
fn a_drop_folder_that_cannot_be_read_is_reported_and_resolved_when_it_is_back() {
    let test = "a_drop_folder_that_cannot_be_read_is_reported_and_resolved_when_it_is_back";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    // expect_every 30 s: a time-driven check every 3 s (a tenth of it), and no overdue alert
    // within the test's few seconds after the reference.
    let cfg = site.write_config(&SiteConfig {
        expect_every: Some("30s"),
        ..SiteConfig::default()
    });
    let mut d = site.start_with_reference(&cfg);
    let mails = || eml_files(&site.outbox);
    assert!(mails().is_empty(), "the reference sends nothing");

    // The folder goes away (an unmounted share looks the same to a reader).
    let away = site.dir.path().join("drop-away");
    std::fs::rename(&site.drop, &away).unwrap();
    // Two checks (3 s apart) must both find it: within 2 × 3 s plus the email's delivery.
    assert!(
        wait_until(Duration::from_secs(20), || mails().len() == 1),
        "no drop-folder alert within 20 s; log:\n{}",
        d.log_text()
    );
    let raw = &mails()[0];
    let subject = header(raw, "Subject");
    assert!(subject.contains("drop folder unreadable"), "{subject}");
    let body = plain(raw);
    assert!(
        body.contains(&format!(
            "the drop folder {} cannot be read: ",
            site.drop.display()
        )) && body.contains("scans dropped there are not seen"),
        "{body}"
    );

    // Back: resolved at the next check, in a second email; nothing fires twice.
    std::fs::rename(&away, &site.drop).unwrap();
    assert!(
        wait_until(Duration::from_secs(20), || mails().len() == 2),
        "no resolution within 20 s; log:\n{}",
        d.log_text()
    );
    // (The file transport names the files at random: find the resolution among both.)
    let again = format!("the drop folder {} can be read again", site.drop.display());
    let bodies: Vec<String> = mails().iter().map(|m| plain(m)).collect();
    assert!(
        bodies.iter().filter(|b| b.contains(&again)).count() == 1,
        "{bodies:#?}"
    );
    // A few more checks: still two emails.
    std::thread::sleep(Duration::from_secs(4));
    assert_eq!(mails().len(), 2);
    d.stop_ok();
}
