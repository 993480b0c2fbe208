#![allow(clippy::unwrap_used, clippy::expect_used)]
//! Delivery over a real SMTP conversation on loopback.
//!
//! The server is Python's aiosmtpd (tests/smtp/server.py) in a venv that tests/smtp/make_venv.sh
//! creates on first use; each test starts its own server on a free port and kills it on drop,
//! pass or fail. The server writes every message it accepted to a folder; the tests parse
//! those files (subject, recipients, both parts, the PNGs decoded pixel for pixel, the
//! Message-ID) instead of trusting the client's word. When the venv cannot be made (no network,
//! no python3), the server tests print that they skipped and why, and pass; the tests that need
//! no server (refused connection, silent server, file transport) always run.

use crate::smtp_support;

use std::io::Cursor;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use chrono::{DateTime, Utc};
use damwatch::alert::mail::{Composed, FieldSummary, MailInput, Picture, Recipients, compose};
use damwatch::alert::rules::{
    EpochInput, EpochOutcome, FieldInput, Level, RuleConfig, StructureRules, evaluate,
    validate_rules,
};
use damwatch::alert::smtp::{FailureClass, Mailer, Stage, TlsMode, TransportKind, send_test};
use damwatch::cluster::{FieldComparison, FieldStatus};
use lettre::message::Mailbox;
use mailparse::{MailHeaderMap, ParsedMail};
use smtp_support::SmtpServer;

use smtp_support::{client_config as config, client_mailer as mailer};

/// A small RGB PNG whose pixels depend on `seed`.
fn png_image(w: u32, h: u32, seed: u8) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut wr = enc.write_header().unwrap();
        wr.write_image_data(&pixels(w, h, seed)).unwrap();
    }
    out
}

fn pixels(w: u32, h: u32, seed: u8) -> Vec<u8> {
    (0..w * h * 3)
        .map(|i| (i as u8).wrapping_mul(seed).wrapping_add(seed))
        .collect()
}

/// Decodes a PNG to (width, height, pixels).
fn decode_png(bytes: &[u8]) -> (u32, u32, Vec<u8>) {
    let mut r = png::Decoder::new(Cursor::new(bytes)).read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size()];
    let info = r.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

fn cmp(id: &str, change_n_m: f64) -> FieldComparison {
    FieldComparison {
        id: id.into(),
        status: FieldStatus::Ok,
        reason: String::new(),
        angle_gon: 0.0123,
        tilt_u_gon: 0.01,
        tilt_v_gon: 0.0,
        centroid_distance_m: change_n_m,
        offset_m: -change_n_m,
        change_n_m,
        diagonal_m: 7.07,
        sigma_tilt_u_gon: 0.001,
        sigma_tilt_v_gon: 0.001,
        sigma_offset_m: 0.001,
        lod95_change_n_m: 0.004,
        chi2: 40.0,
        significant: true,
        c2c: None,
    }
}

fn acquired() -> DateTime<Utc> {
    DateTime::parse_from_rfc3339("2026-12-12T08:00:00Z")
        .unwrap()
        .to_utc()
}

/// Runs the real rules on one epoch (a warning at 30 mm, an alarm at 50 mm; field 001_002 at
/// 62 mm fires both, 001_003 at 41 mm the warning only) and composes its mail.
fn alert_mail(raster: Picture, trend: Picture) -> Composed {
    let rule = |level, above| RuleConfig {
        name: None,
        metric: "change_n".into(),
        level,
        above,
        clear_below: None,
        persistence: None,
        min_duration: None,
        require_significant: true,
        max_p: None,
        min_epochs: None,
        repeat_every: None,
    };
    let rules = StructureRules {
        structure: "klimkowka-downstream".into(),
        rules: validate_rules(
            &[rule(Level::Warning, 0.030), rule(Level::Alarm, 0.050)],
            "structure[0]",
        )
        .unwrap(),
        control_fields: vec![],
        expect_every: None,
        implausible_level: Level::Alarm,
        unusable_level: Level::Warning,
    };
    let comps = [
        cmp("001_002", 0.062),
        cmp("001_003", 0.041),
        cmp("000_000", 0.002),
    ];
    let input = EpochInput {
        epoch_id: 42,
        acquired_at: acquired(),
        outcome: EpochOutcome::Accepted,
        fields: comps
            .iter()
            .map(|c| FieldInput {
                field: c.id.clone(),
                previous_status: Some(FieldStatus::Ok),
                vs_reference: c.clone(),
                vs_previous: None,
                trends: Default::default(),
            })
            .collect(),
    };
    let ev = evaluate(&rules, &[], &input, &[], acquired());
    assert_eq!(ev.transitions.len(), 3);
    let summaries: Vec<FieldSummary> = comps.iter().map(|c| FieldSummary::new(c, None)).collect();
    let from: Mailbox = "damwatch <damwatch@dam.example.org>".parse().unwrap();
    let lists = Recipients {
        warning: vec!["engineer@dam.example.org".into()],
        alarm: vec![
            "Engineer <engineer@dam.example.org>".into(),
            "safety@dam.example.org".into(),
        ],
    }
    .validate("structure[0].recipients")
    .unwrap();
    compose(&MailInput {
        structure: "klimkowka-downstream",
        epoch_id: 42,
        acquired_at: acquired(),
        sequence: 0,
        transitions: &ev.transitions,
        still_firing: &[],
        fields: &summaries,
        change_raster: raster,
        trend_plot: trend,
        from: &from,
        recipients: &lists,
        date: acquired(),
    })
    .unwrap()
}

/// Every leaf part of a parsed mail.
fn leaves<'a>(m: &'a ParsedMail<'a>, out: &mut Vec<&'a ParsedMail<'a>>) {
    if m.subparts.is_empty() {
        out.push(m);
    }
    for p in &m.subparts {
        leaves(p, out);
    }
}

/// Checks a received alert mail against what was composed; returns the PNG parts'
/// (Content-ID, bytes).
fn check_received(raw: &[u8], composed: &Composed) -> Vec<(String, Vec<u8>)> {
    let m = mailparse::parse_mail(raw).unwrap();
    assert_eq!(
        m.headers.get_first_value("Subject").as_deref(),
        Some(composed.subject.as_str())
    );
    assert_eq!(
        m.headers.get_first_value("Message-ID").as_deref(),
        Some("<damwatch.klimkowka-downstream.42.0@dam.example.org>")
    );
    let to = m.headers.get_first_value("To").unwrap();
    assert!(
        to.contains("engineer@dam.example.org") && to.contains("safety@dam.example.org"),
        "{to}"
    );
    assert_eq!(m.ctype.mimetype, "multipart/alternative");
    let mut parts = Vec::new();
    leaves(&m, &mut parts);
    let text: Vec<_> = parts
        .iter()
        .filter(|p| p.ctype.mimetype == "text/plain")
        .collect();
    let html: Vec<_> = parts
        .iter()
        .filter(|p| p.ctype.mimetype == "text/html")
        .collect();
    assert_eq!((text.len(), html.len()), (1, 1));
    let text = text[0].get_body().unwrap();
    let html = html[0].get_body().unwrap();
    for f in ["001_002", "001_003"] {
        assert!(text.contains(f) && html.contains(f), "{f} missing");
    }
    assert!(
        !text.contains("000_000"),
        "a field without transition is listed"
    );
    // 62 mm change N, shown in millimetres with one decimal in both parts.
    assert!(text.contains("62.0") && html.contains("62.0"));
    assert!(html.contains("<table"));
    parts
        .iter()
        .filter(|p| p.ctype.mimetype == "image/png")
        .map(|p| {
            let cid = p.headers.get_first_value("Content-ID").unwrap();
            let bare = cid.trim_matches(|c| c == '<' || c == '>').to_string();
            assert!(
                html.contains(&format!("cid:{bare}")),
                "HTML does not show {cid}"
            );
            (bare, p.get_body_raw().unwrap())
        })
        .collect()
}

#[tokio::test]
async fn plain_smtp_on_localhost_delivers_the_alert_mail_intact() {
    let Some(server) = SmtpServer::start("plain_smtp_on_localhost", "plain", None) else {
        return;
    };
    let m = mailer(&config(server.port, TlsMode::None));
    let raster = png_image(24, 16, 3);
    let trend = png_image(40, 20, 7);
    let mail = alert_mail(Ok(raster.clone()), Ok(trend.clone()));
    assert!(mail.subject.starts_with("[ALARM] klimkowka-downstream: "));

    let reply = m.send(&mail.message).await.unwrap();
    // aiosmtpd's answer to DATA, as server.py words it.
    assert_eq!(reply.code, 250);
    assert_eq!(reply.text, "2.0.0 Ok: queued as DW0001");

    let (raw, meta) = server.message(1);
    let mut want: Vec<String> = mail.to.iter().map(|m| m.email.to_string()).collect();
    want.sort();
    let mut got: Vec<String> = meta["rcpt_tos"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    got.sort();
    assert_eq!(got, want);
    assert_eq!(meta["mail_from"], "damwatch@dam.example.org");
    assert_eq!(meta["tls"], false);
    let pngs = check_received(&raw, &mail);
    assert_eq!(pngs.len(), 2);
    let find = |prefix: &str| {
        pngs.iter()
            .find(|(cid, _)| cid.starts_with(prefix))
            .map(|(_, b)| decode_png(b))
            .unwrap()
    };
    assert_eq!(find("change-n."), (24, 16, pixels(24, 16, 3)));
    assert_eq!(find("trend."), (40, 20, pixels(40, 20, 7)));

    // A retry of the same outbox row is recognisably the same message: same bytes, same id.
    let again = alert_mail(Ok(raster), Ok(trend));
    assert_eq!(again.message_id, mail.message_id);
    m.send(&again.message).await.unwrap();
    assert_eq!(server.message(2).0, raw);

    // Pictures that could not be rendered: a note instead, no image parts.
    let bare = alert_mail(
        Err("the change-N raster is not implemented yet".into()),
        Ok(vec![1, 2]),
    );
    m.send(&bare.message).await.unwrap();
    let (raw3, _) = server.message(3);
    assert!(check_received(&raw3, &bare).is_empty());
    let parsed = mailparse::parse_mail(&raw3).unwrap();
    let mut parts = Vec::new();
    leaves(&parsed, &mut parts);
    let html = parts
        .iter()
        .find(|p| p.ctype.mimetype == "text/html")
        .unwrap()
        .get_body()
        .unwrap();
    assert!(html.contains("Not available: the change-N raster is not implemented yet"));
    assert!(html.contains("Not available: not a PNG image (2 bytes)"));

    // damwatch test-email.
    let reply = send_test(
        &config(server.port, TlsMode::None),
        "engineer@dam.example.org",
    )
    .await
    .unwrap();
    assert_eq!(reply.text, "2.0.0 Ok: queued as DW0004");
    let (raw4, meta4) = server.message(4);
    let t = mailparse::parse_mail(&raw4).unwrap();
    assert!(
        t.headers
            .get_first_value("Subject")
            .unwrap()
            .starts_with("[TEST] damwatch")
    );
    assert_eq!(meta4["rcpt_tos"][0], "engineer@dam.example.org");

    // STARTTLS required by the config but not offered: refused before anything is sent.
    let mut c = config(server.port, TlsMode::Starttls);
    c.ca_file = None;
    let e = mailer(&c).send(&mail.message).await.unwrap_err();
    assert_eq!(
        (e.stage, e.class),
        (Stage::Starttls, FailureClass::Permanent)
    );
    assert!(e.text.contains("does not offer STARTTLS"), "{e}");
    assert_eq!(server.count(), 4);
}

#[tokio::test]
async fn starttls_with_a_generated_certificate() {
    let Some(server) = SmtpServer::start("starttls", "starttls", None) else {
        return;
    };
    let mail = alert_mail(Ok(png_image(8, 8, 1)), Ok(png_image(8, 8, 2)));
    let mut c = config(server.port, TlsMode::Starttls);
    c.ca_file = Some(server.path("ca.pem"));
    let reply = mailer(&c).send(&mail.message).await.unwrap();
    assert_eq!(reply.code, 250);
    let (raw, meta) = server.message(1);
    assert_eq!(meta["tls"], true);
    assert_eq!(check_received(&raw, &mail).len(), 2);

    // A client that trusts another CA must refuse this server's certificate: permanent.
    c.ca_file = Some(server.path("other-ca.pem"));
    let e = mailer(&c).send(&mail.message).await.unwrap_err();
    assert_eq!(
        (e.stage, e.class),
        (Stage::Starttls, FailureClass::Permanent),
        "{e}"
    );
    assert!(e.text.to_lowercase().contains("tls"), "{e}");

    // Plain to a server that requires STARTTLS: its 530 comes back verbatim, permanent.
    let mut plain = config(server.port, TlsMode::None);
    plain.allow_plain = false;
    let e = mailer(&plain).send(&mail.message).await.unwrap_err();
    assert_eq!(
        (e.class, e.code),
        (FailureClass::Permanent, Some(530)),
        "{e}"
    );
    assert!(e.text.contains("STARTTLS"), "{e}");
    assert_eq!(server.count(), 1);
}

#[tokio::test]
async fn auth_is_required_and_a_wrong_password_is_a_permanent_failure() {
    const PW: &str = "correct horse battery staple";
    let Some(server) = SmtpServer::start("auth", "starttls", Some(&format!("damwatch:{PW}")))
    else {
        return;
    };
    let mail = alert_mail(Ok(png_image(4, 4, 9)), Err("no trend yet".into()));
    let secrets = tempfile::tempdir().unwrap();
    let good = secrets.path().join("good");
    let bad = secrets.path().join("bad");
    std::fs::write(&good, format!("{PW}\n")).unwrap();
    std::fs::write(&bad, "Tr0ub4dor&3\n").unwrap();
    let mut c = config(server.port, TlsMode::Starttls);
    c.ca_file = Some(server.path("ca.pem"));
    c.username = Some("damwatch".into());

    c.password_file = Some(good);
    mailer(&c).send(&mail.message).await.unwrap();
    let (_, meta) = server.message(1);
    assert_eq!(
        (&meta["authenticated"], &meta["login"], &meta["tls"]),
        (&true.into(), &"damwatch".into(), &true.into())
    );

    // The systemd credential, when there is no password_file.
    let creds = tempfile::tempdir().unwrap();
    std::fs::write(creds.path().join("smtp-password"), PW).unwrap();
    let mut viacred = c.clone();
    viacred.password_file = None;
    let m =
        Mailer::with_credentials_directory(&viacred.validate("smtp").unwrap(), Some(creds.path()))
            .unwrap();
    m.send(&mail.message).await.unwrap();
    assert_eq!(server.count(), 2);

    // Wrong password: the server's own words, permanent, and no password in sight.
    c.password_file = Some(bad);
    let e = mailer(&c).send(&mail.message).await.unwrap_err();
    assert_eq!(
        (e.stage, e.class, e.code),
        (Stage::Auth, FailureClass::Permanent, Some(535)),
        "{e}"
    );
    assert!(e.text.contains("Authentication credentials invalid"), "{e}");
    let shown = format!("{e} {e:?} {:?}", mailer(&c));
    assert!(
        !shown.contains("Tr0ub4dor") && !shown.contains("horse"),
        "{shown}"
    );

    // No AUTH at all: refused at MAIL with 530.
    let mut anon = c.clone();
    anon.username = None;
    anon.password_file = None;
    let e = mailer(&anon).send(&mail.message).await.unwrap_err();
    assert_eq!(
        (e.stage, e.class, e.code),
        (Stage::Message, FailureClass::Permanent, Some(530))
    );

    // Recipient refusals keep their class: 550 permanent, 451 transient.
    c.password_file = Some(secrets.path().join("good"));
    for (rcpt, code, class) in [
        ("reject@dam.example.org", 550, FailureClass::Permanent),
        ("tempfail@dam.example.org", 451, FailureClass::Transient),
    ] {
        let msg = lettre::Message::builder()
            .from("damwatch@dam.example.org".parse().unwrap())
            .to(rcpt.parse().unwrap())
            .subject("x")
            .body("x".to_string())
            .unwrap();
        let e = mailer(&c).send(&msg).await.unwrap_err();
        assert_eq!(
            (e.stage, e.class, e.code),
            (Stage::Message, class, Some(code)),
            "{e}"
        );
        assert!(e.text.contains(if code == 550 {
            "no such mailbox"
        } else {
            "try again later"
        }));
        assert_eq!(e.is_transient(), class == FailureClass::Transient);
    }
    assert_eq!(server.count(), 2);
}

#[tokio::test]
async fn implicit_tls_with_auth() {
    let Some(server) = SmtpServer::start("implicit_tls", "tls", Some("damwatch:pw-tls")) else {
        return;
    };
    let secrets = tempfile::tempdir().unwrap();
    std::fs::write(secrets.path().join("pw"), "pw-tls").unwrap();
    let mut c = config(server.port, TlsMode::Tls);
    c.ca_file = Some(server.path("ca.pem"));
    c.username = Some("damwatch".into());
    c.password_file = Some(secrets.path().join("pw"));
    let mail = alert_mail(Ok(png_image(5, 3, 4)), Ok(png_image(3, 5, 5)));
    let reply = mailer(&c).send(&mail.message).await.unwrap();
    assert_eq!(reply.text, "2.0.0 Ok: queued as DW0001");
    let (raw, meta) = server.message(1);
    assert_eq!(
        (&meta["tls"], &meta["authenticated"]),
        (&true.into(), &true.into())
    );
    assert_eq!(check_received(&raw, &mail).len(), 2);
}

#[tokio::test]
async fn a_server_that_is_down_or_silent_is_a_quick_transient_error() {
    let mail = alert_mail(Err("-".into()), Err("-".into()));

    // Refused: a port that was just free (bound, then released).
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut c = config(port, TlsMode::None);
    c.timeout = Some("300ms".into());
    let t = Instant::now();
    let e = mailer(&c).send(&mail.message).await.unwrap_err();
    assert_eq!(
        (e.stage, e.class, e.code),
        (Stage::Connect, FailureClass::Transient, None),
        "{e}"
    );
    // A refused loopback connect returns at once; 2 s is margin for a loaded machine.
    assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());

    // Silent: the kernel completes the handshake (listen backlog) but nobody greets.
    let silent = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let mut c = config(silent.local_addr().unwrap().port(), TlsMode::None);
    c.timeout = Some("300ms".into());
    let t = Instant::now();
    let e = mailer(&c).send(&mail.message).await.unwrap_err();
    let took = t.elapsed();
    assert_eq!(
        (e.stage, e.class),
        (Stage::Connect, FailureClass::Transient),
        "{e}"
    );
    // The wait is the 300 ms stage limit, then the error: ≥ 300 ms, and < 2 s as above.
    assert!(
        took >= Duration::from_millis(300) && took < Duration::from_secs(2),
        "{took:?}"
    );
    drop(silent);
}

#[tokio::test]
async fn file_transport_writes_an_eml_file() {
    let outbox = tempfile::tempdir().unwrap();
    let dir = outbox.path().join("outbox");
    let mut c = config(0, TlsMode::None);
    c.host = None;
    c.port = None;
    c.transport = TransportKind::File;
    c.outbox_dir = Some(dir.clone());
    let mail = alert_mail(Ok(png_image(6, 6, 11)), Ok(png_image(2, 9, 13)));
    let reply = mailer(&c).send(&mail.message).await.unwrap();
    assert_eq!(reply.code, 250);
    let files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(files.len(), 1);
    assert_eq!(files[0].extension().unwrap(), "eml");
    assert!(reply.text.contains(&files[0].display().to_string()));
    let raw = std::fs::read(&files[0]).unwrap();
    let pngs = check_received(&raw, &mail);
    let decoded: Vec<_> = pngs.iter().map(|(_, b)| decode_png(b).0).collect();
    assert_eq!(decoded, [6, 2]);
}
