#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The real `damwatch run` binary delivering its alert email over STARTTLS with AUTH to the
//! loopback aiosmtpd (tests/smtp/server.py, a throwaway CA from trustme, trusted through
//! `smtp.ca_file`; the password from `smtp.password_file`). The server records whether the
//! session was encrypted and who authenticated; the message arrives once with both pictures.

mod daemon_support;

use std::time::Duration;

use daemon_support::{Daemon, Db, SmtpServer, drop_epoch, header, las_works, wait_until, wall};

const PASSWORD: &str = "correct horse battery staple";

fn pngs(p: &mailparse::ParsedMail<'_>, out: &mut Vec<Vec<u8>>) {
    if p.ctype.mimetype == "image/png" {
        out.push(p.get_body_raw().unwrap());
    }
    for s in &p.subparts {
        pngs(s, out);
    }
}

#[test]
fn the_daemon_sends_over_starttls_with_auth() {
    let test = "the_daemon_sends_over_starttls_with_auth";
    let Some(server) = SmtpServer::start(test, "starttls", Some(&format!("damwatch:{PASSWORD}")))
    else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let drop = dir.path().join("drop");
    std::fs::create_dir_all(&drop).unwrap();
    let first = drop_epoch(&drop, &wall(0, &[]));
    if !las_works(test, &first) {
        return;
    }
    // 20 mm against a 10 mm limit: fires (see daemon_signals for the margin).
    drop_epoch(&drop, &wall(1, &[("001_002", 0.020)]));
    let pw = dir.path().join("smtp-password");
    std::fs::write(&pw, format!("{PASSWORD}\n")).unwrap();
    let cfg = dir.path().join("damwatch.toml");
    std::fs::write(
        &cfg,
        format!(
            r#"
version = 1
[store]
path = "damwatch.db"
[daemon]
settle = "100ms"
[smtp]
host = "127.0.0.1"
port = {port}
tls = "starttls"
ca_file = "{ca}"
username = "damwatch"
password_file = "{pw}"
from = "damwatch <damwatch@dam.example.org>"
timeout = "5s"
  [smtp.retry]
  initial = "200ms"
  max = "1s"
[[structure]]
name = "wall"
drop = "drop"
surface = "concrete"
field_size = 2.0
  [structure.recipients]
  warning = ["eng@dam.example.org"]
  [[structure.rule]]
  name = "moved"
  metric = "offset"
  level = "warning"
  above = 0.01
"#,
            port = server.port,
            ca = server.out.path().join("ca.pem").display(),
            pw = pw.display(),
        ),
    )
    .unwrap();
    let db = Db::new(&dir.path().join("damwatch.db"));
    let mut d = Daemon::start(&cfg, &dir.path().join("daemon.log"));
    assert!(
        wait_until(Duration::from_secs(60), || db
            .count("SELECT COUNT(*) FROM outbox WHERE status = 'sent'")
            == 1),
        "not delivered; outbox {:?}; log:\n{}",
        db.rows("SELECT status, attempts, last_error FROM outbox"),
        d.log_text()
    );
    let st = d.stop(Duration::from_secs(10));
    assert!(st.success(), "exit {st}");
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
    let mut images = Vec::new();
    pngs(&mailparse::parse_mail(raw).unwrap(), &mut images);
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
