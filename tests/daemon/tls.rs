#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The real `damwatch run` binary delivering its alert email over STARTTLS with AUTH to the
//! loopback aiosmtpd (tests/smtp/server.py, a throwaway CA from trustme, trusted through
//! `smtp.ca_file`; the password from `smtp.password_file`). The server records whether the
//! session was encrypted and who authenticated; the message arrives once with both pictures.

use crate::daemon_support;

use std::time::Duration;

use daemon_support::{
    Site, SiteConfig, SmtpServer, drop_epoch, header, moved_rule, png_parts, wait_until, wall,
};

const PASSWORD: &str = "correct horse battery staple";

#[test]
fn the_daemon_sends_over_starttls_with_auth() {
    let test = "the_daemon_sends_over_starttls_with_auth";
    let Some(server) = SmtpServer::start(test, "starttls", Some(&format!("damwatch:{PASSWORD}")))
    else {
        return;
    };
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    // 20 mm against a 10 mm limit: fires (see daemon_signals for the margin).
    drop_epoch(&site.drop, &wall(1, &[("001_002", 0.020)]));
    let pw = site.dir.path().join("smtp-password");
    std::fs::write(&pw, format!("{PASSWORD}\n")).unwrap();
    let smtp = format!(
        "host = \"127.0.0.1\"\nport = {port}\ntls = \"starttls\"\nca_file = {ca:?}\n\
         username = \"damwatch\"\npassword_file = {pw:?}\ntimeout = \"5s\"\n\
         [smtp.retry]\ninitial = \"200ms\"\nmax = \"1s\"\n",
        port = server.port,
        ca = server.path("ca.pem").display().to_string(),
        pw = pw.display().to_string(),
    );
    let cfg = site.write_config(&SiteConfig {
        rescan_every: None,
        smtp: Some(smtp),
        rules: moved_rule(None),
        ..SiteConfig::default()
    });
    let db = &site.db;
    let mut d = site.start(&cfg);
    assert!(
        wait_until(Duration::from_secs(60), || db
            .count("SELECT COUNT(*) FROM outbox WHERE status = 'sent'")
            == 1),
        "not delivered; outbox {:?}; log:\n{}",
        db.rows("SELECT status, attempts, last_error FROM outbox"),
        d.log_text()
    );
    d.stop_ok();
    let msgs = server.messages();
    assert_eq!(msgs.len(), 1);
    let (raw, meta) = &msgs[0];
    assert_eq!(meta["tls"], true, "{meta}");
    assert_eq!(meta["authenticated"], true, "{meta}");
    assert_eq!(meta["login"], "damwatch", "{meta}");
    assert_eq!(meta["rcpt_tos"][0], "eng@dam.example.org", "{meta}");
    assert!(header(raw, "Subject").contains("1 field firing"));
    assert_eq!(
        header(raw, "Message-ID"),
        db.rows("SELECT message_id FROM outbox")[0][0]
    );
    let images = png_parts(raw);
    assert_eq!(images.len(), 2, "raster and trend plot");
    for img in &images {
        let mut r = png::Decoder::new(std::io::Cursor::new(img))
            .read_info()
            .unwrap();
        let mut buf = vec![0; r.output_buffer_size()];
        r.next_frame(&mut buf).unwrap();
    }
    // The password never reaches the log.
    assert!(!d.log_text().contains(PASSWORD));
}
