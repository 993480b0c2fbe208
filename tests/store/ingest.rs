//! The epoch pipeline into a real SQLite file: the reference freezes the frame, later epochs are
//! compared with it and with their predecessor by acquisition time (late, older epochs included),
//! re-ingesting is a no-op, rebaselines are recorded, and an ingest is all or nothing at every
//! statement.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use crate::store_support;

use damwatch::analyze::{analyze, field_json};
use damwatch::cloud::spill::MemoryCloud;
use damwatch::ingest::{self, IngestError, IngestOptions, IngestOutcome, IngestSummary};
use damwatch::store::report::{EpochSel, epoch_report, field_trends};
use damwatch::store::results::Against;
use damwatch::store::{FailAt, Metric, StoreError, StoreTx, alerts, epochs, results};
use store_support::{Wall, counts, epoch, meta, still, structure, temp_store};

/// 6 m × 4 m in 2 m fields: 3 × 2 = 6 fields, small enough to fail every statement in turn.
const SMALL: Wall = Wall {
    width_m: 6.0,
    height_m: 4.0,
    points: 2400,
    sigma_m: 0.002,
};

fn accepted(o: IngestOutcome) -> IngestSummary {
    match o {
        IngestOutcome::Accepted(s) => s,
        other => panic!("expected an accepted epoch, got {other:?}"),
    }
}

async fn put(
    store: &damwatch::store::Store,
    cfg: &damwatch::config::StructureConfig,
    cloud: &MemoryCloud,
    tag: &str,
    days: i64,
) -> IngestSummary {
    accepted(
        ingest::ingest(
            store,
            cfg,
            cloud,
            &meta(tag, days),
            &IngestOptions::default(),
        )
        .await
        .unwrap(),
    )
}

/// Moves a whole epoch 5 mm outward (+y): a clear, significant offset in every field.
fn pushed(p: [f64; 3]) -> [f64; 3] {
    let _ = p;
    [0.0, 0.005, 0.0]
}

#[tokio::test]
async fn report_json_has_the_analyze_keys_and_values_plus_previous() {
    let (_dir, store) = temp_store().await;
    let cfg = structure("wall-a", 2.0);
    let r = epoch(&SMALL, 1, still);
    let c1 = epoch(&SMALL, 2, still);
    let c2 = epoch(&SMALL, 3, pushed);
    let s0 = put(&store, &cfg, &r, "r", 0).await;
    assert!(s0.is_reference);
    assert_eq!(s0.fields, 6);
    put(&store, &cfg, &c1, "c1", 30).await;
    let opts = IngestOptions {
        reference_points: Some(&r),
        ..IngestOptions::default()
    };
    let s2 = accepted(
        ingest::ingest(&store, &cfg, &c2, &meta("c2", 60), &opts)
            .await
            .unwrap(),
    );
    assert_eq!(s2.reference_epoch_id, s0.epoch_id);
    assert_eq!(s2.previous_epoch_id, Some(s0.epoch_id + 1));
    // 5 mm against σ_offset ≈ 2 mm/sqrt(400)·sqrt(2) = 0.14 mm: every field is significant.
    assert_eq!(s2.significant, 6);

    // The same computation in memory, without the store.
    let a = analyze(&r, &c2, &cfg.analysis_options()).unwrap();
    let direct = a.to_json();
    let rep = epoch_report(&store, "wall-a", EpochSel::Latest)
        .await
        .unwrap();
    let json = rep.to_json();
    assert_eq!(json["structure"], "wall-a");
    assert_eq!(json["epoch"]["id"], s2.epoch_id);
    assert_eq!(json["epoch"]["acquired_at_source"], "sidecar");
    assert_eq!(json["epoch"]["previous_epoch"], s2.epoch_id - 1);
    assert_eq!(json["frame"], direct["frame"]);
    let fields = json["fields"].as_array().unwrap();
    let dfields = direct["fields"].as_array().unwrap();
    assert_eq!(fields.len(), dfields.len());
    for (f, d) in fields.iter().zip(dfields) {
        let mut f = f.as_object().unwrap().clone();
        let prev = f.remove("previous").unwrap();
        // Same keys and, since f64 round-trips through SQLite exactly, the same values.
        assert_eq!(&serde_json::Value::Object(f), d);
        assert_eq!(prev["epoch"], s2.epoch_id - 1);
        for k in ["change_n_m", "offset_m", "angle_gon", "chi2", "significant"] {
            assert!(prev.get(k).is_some(), "previous lacks {k}");
        }
        assert_eq!(prev["significant"], true);
    }
    // field_json is the shared definition: check one key list explicitly against it.
    let keys: Vec<String> = field_json(
        &a.grid.fields[0],
        &a.reference.fields[0],
        &a.current.fields[0],
        &a.comparison.fields[0],
    )
    .as_object()
    .unwrap()
    .keys()
    .cloned()
    .collect();
    let mut got: Vec<String> = fields[0].as_object().unwrap().keys().cloned().collect();
    got.retain(|k| k != "previous");
    assert_eq!(got, keys);
}

#[tokio::test]
async fn a_file_that_changed_while_it_was_read_is_not_stored() {
    use damwatch::simulate::{SimFormat, SimSpec, write_epoch};
    let (dir, store) = temp_store().await;
    let cfg = structure("wall-changed", 2.0);
    let path = dir.path().join("scan.las");
    let spec = SimSpec {
        size_m: [6.0, 4.0],
        spacing_m: 0.05,
        ..SimSpec::default()
    };
    write_epoch(&spec, &path, SimFormat::Las).unwrap();
    let points =
        damwatch::cloud::spill::replay_file(&path, &damwatch::cloud::ReadOptions::default())
            .unwrap();
    let meta = ingest::epoch_meta(&path, points.as_ref()).unwrap();
    // The scanner program appends to the file after it was hashed.
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(&path)
        .unwrap();
    std::io::Write::write_all(&mut f, &[0u8; 30]).unwrap();
    drop(f);
    let ingest_with = async |meta: &ingest::EpochMeta| {
        let opts = IngestOptions::default();
        ingest::ingest(&store, &cfg, points.as_ref(), meta, &opts).await
    };
    let e = ingest_with(&meta).await.unwrap_err();
    assert!(matches!(e, IngestError::Changed { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("scan.las") && msg.contains("changed while it was being read"),
        "{msg}"
    );
    assert!(msg.contains("nothing was stored"), "{msg}");
    assert!(
        counts(&store).await.iter().all(|(_, n)| *n == 0),
        "{:?}",
        counts(&store).await
    );
    // Unchanged since its new hash, the same file goes in.
    let meta = ingest::epoch_meta(&path, points.as_ref()).unwrap();
    let o = ingest_with(&meta).await.unwrap();
    assert!(matches!(o, IngestOutcome::Accepted(_)), "{o}");
}

/// A failure is not the content's last word: the same content failing the same way again stores
/// nothing new, but the same content with another outcome (accepted after a fix of damwatch or
/// of the configuration, say) is stored, and the failed row keeps its history under a key of its
/// own.
#[tokio::test]
async fn content_that_failed_is_processed_again_and_stored_when_its_outcome_differs() {
    let (_dir, store) = temp_store().await;
    let cfg = structure("wall-again", 2.0);
    // A first epoch without points fails (a later one would be accepted with every field
    // without data).
    let empty = MemoryCloud::new(Vec::new(), None);
    let fail = |cloud: &MemoryCloud| {
        let (store, cfg, cloud) = (store.clone(), cfg.clone(), cloud.clone());
        async move {
            ingest::ingest(
                &store,
                &cfg,
                &cloud,
                &meta("c", 7),
                &IngestOptions::default(),
            )
            .await
            .unwrap()
        }
    };
    let first = fail(&empty).await;
    let IngestOutcome::Failed { epoch_id: old, .. } = first else {
        panic!("expected a failed epoch, got {first:?}");
    };
    let before = counts(&store).await;
    // The same failure again: a duplicate of the failed epoch, nothing written.
    let again = fail(&empty).await;
    match &again {
        IngestOutcome::Duplicate {
            epoch_id, status, ..
        } => assert_eq!((*epoch_id, status.as_str()), (old, "failed")),
        other => panic!("expected a duplicate of the failure, got {other:?}"),
    }
    assert!(again.to_string().contains("fails the same way"), "{again}");
    assert_eq!(counts(&store).await, before);
    // The same content hash with points now: accepted as a new epoch (the reference).
    let c = epoch(&SMALL, 2, still);
    let s = accepted(fail(&c).await);
    assert!(s.epoch_id > old && s.is_reference, "{s:?}");
    let mut conn = store.conn().await.unwrap();
    let hash = meta("c", 7).sha256;
    let kept = epochs::by_id(&mut conn, old).await.unwrap().unwrap();
    assert_eq!(kept.status, "failed");
    assert_eq!(kept.sha256, format!("superseded:{hash}:{old}"));
    let now = epochs::by_hash(&mut conn, kept.structure_id, &hash)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(now.id, s.epoch_id);
    drop(conn);
    // And once accepted, the content is a plain duplicate, whatever happens to it later.
    match fail(&empty).await {
        IngestOutcome::Duplicate {
            epoch_id, status, ..
        } => assert_eq!((epoch_id, status.as_str()), (s.epoch_id, "accepted")),
        other => panic!("expected a duplicate of the accepted epoch, got {other:?}"),
    }
}

#[tokio::test]
async fn c2c_runs_against_the_reference_file_only_while_it_is_the_stored_one() {
    use damwatch::cluster::Surface;
    use damwatch::config::StructureConfig;
    use damwatch::simulate::{FieldDeformation, SimFormat, SimSpec, write_epoch};
    let (dir, store) = temp_store().await;
    let cfg = StructureConfig::new("wall-ref-file", Surface::Concrete, [2.0, 2.0]);
    let read = damwatch::cloud::ReadOptions::default();
    let spec = |seed: u64, offset_m: f64| {
        let mut s = SimSpec {
            size_m: [8.0, 6.0],
            spacing_m: 0.02,
            seed,
            ..SimSpec::default()
        };
        s.deformations.insert(
            "001_002".into(),
            FieldDeformation {
                offset_m,
                ..FieldDeformation::default()
            },
        );
        s
    };
    let file = |name: &str, s: &SimSpec| {
        let p = dir.path().join(name);
        write_epoch(s, &p, SimFormat::Las).unwrap();
        p
    };
    let reference = file("ref.las", &spec(1, 0.0));
    // A 1 cm move of one field: far over its level of detection, so C2C runs for it.
    let moved = [
        file("cur1.las", &spec(2, 0.01)),
        file("cur2.las", &spec(3, 0.01)),
        file("cur3.las", &spec(4, 0.01)),
    ];
    let c2c_rows = |epoch_id: i64| {
        let store = store.clone();
        async move {
            sqlx::query_scalar::<_, i64>(
                "SELECT COUNT(*) FROM comparisons WHERE epoch_id = ? AND c2c_points IS NOT NULL",
            )
            .bind(epoch_id)
            .fetch_one(store.pool())
            .await
            .unwrap()
        }
    };
    let accepted = |o: Vec<IngestOutcome>| match o.last() {
        Some(IngestOutcome::Accepted(s)) => s.clone(),
        other => panic!("not accepted: {other:?}"),
    };
    accepted(
        ingest::ingest_file(&store, &cfg, &reference, &read)
            .await
            .unwrap(),
    );
    let s = accepted(
        ingest::ingest_file(&store, &cfg, &moved[0], &read)
            .await
            .unwrap(),
    );
    assert!(c2c_rows(s.epoch_id).await >= 1, "{s:?}");
    assert_eq!(s.c2c_note, None);
    // Moved to archive/ beside it (what the daemon does with on_done = "archive"): still found.
    let archived = dir.path().join("archive").join("ref.las");
    std::fs::create_dir_all(archived.parent().unwrap()).unwrap();
    std::fs::rename(&reference, &archived).unwrap();
    let s = accepted(
        ingest::ingest_file(&store, &cfg, &moved[1], &read)
            .await
            .unwrap(),
    );
    assert!(c2c_rows(s.epoch_id).await >= 1, "{s:?}");
    // The reference's file is edited afterwards (same size, other bytes: one point's
    // coordinates): its points are no longer the stored fit's, so C2C must not use them.
    let mut bytes = std::fs::read(&archived).unwrap();
    let n = bytes.len();
    bytes[n - 20] ^= 0x55;
    std::fs::write(&archived, &bytes).unwrap();
    let s = accepted(
        ingest::ingest_file(&store, &cfg, &moved[2], &read)
            .await
            .unwrap(),
    );
    assert_eq!(c2c_rows(s.epoch_id).await, 0, "{s:?}");
    assert!(
        s.c2c_note
            .as_deref()
            .is_some_and(|n| n.contains("not available")),
        "{s:?}"
    );
}

#[tokio::test]
async fn the_same_content_twice_is_a_no_op() {
    let (_dir, store) = temp_store().await;
    let cfg = structure("wall-b", 2.0);
    let r = epoch(&SMALL, 1, still);
    let c = epoch(&SMALL, 2, still);
    put(&store, &cfg, &r, "r", 0).await;
    let s = put(&store, &cfg, &c, "c", 10).await;
    let before = counts(&store).await;
    for tag in ["c", "r"] {
        let o = ingest::ingest(&store, &cfg, &c, &meta(tag, 99), &IngestOptions::default())
            .await
            .unwrap();
        match &o {
            IngestOutcome::Duplicate { epoch_id, .. } => {
                assert_eq!(*epoch_id, if tag == "c" { s.epoch_id } else { 1 })
            }
            other => panic!("expected a duplicate, got {other:?}"),
        }
        assert!(o.to_string().contains("nothing to do"), "{o}");
    }
    assert_eq!(counts(&store).await, before);
}

#[tokio::test]
async fn a_failed_first_epoch_is_recorded_and_the_next_becomes_the_reference() {
    let (_dir, store) = temp_store().await;
    let cfg = structure("wall-c", 2.0);
    let empty = MemoryCloud::new(Vec::new(), None);
    let o = ingest::ingest(
        &store,
        &cfg,
        &empty,
        &meta("empty", 0),
        &IngestOptions::default(),
    )
    .await
    .unwrap();
    let IngestOutcome::Failed {
        epoch_id, error, ..
    } = o
    else {
        panic!("expected a failed epoch, got {o:?}");
    };
    assert!(error.contains("no points"), "{error}");
    let mut c = store.conn().await.unwrap();
    let e = epochs::by_id(&mut c, epoch_id).await.unwrap().unwrap();
    assert_eq!(e.status, "failed");
    assert_eq!(e.error.as_deref(), Some(error.as_str()));
    drop(c);
    let r = epoch(&SMALL, 1, still);
    let s = put(&store, &cfg, &r, "r", 1).await;
    assert!(s.is_reference);
}

#[tokio::test]
async fn a_late_older_epoch_is_placed_by_acquisition_time() {
    let (_dir, store) = temp_store().await;
    let cfg = structure("wall-d", 2.0);
    let r = epoch(&SMALL, 1, still);
    let e2 = epoch(&SMALL, 2, still);
    let e1 = epoch(&SMALL, 3, pushed);
    let sr = put(&store, &cfg, &r, "r", 0).await;
    let s2 = put(&store, &cfg, &e2, "e2", 180).await;
    assert_eq!(s2.previous_epoch_id, Some(sr.epoch_id));
    // Arrives last, acquired in between.
    let s1 = put(&store, &cfg, &e1, "e1", 90).await;
    assert_eq!(s1.previous_epoch_id, Some(sr.epoch_id));
    assert_eq!(s1.next_epoch_id, Some(s2.epoch_id));

    let mut c = store.conn().await.unwrap();
    // e2 keeps its old 'previous' comparison (against r) and gains one against e1.
    let old = results::comparisons_of(&mut c, s2.epoch_id, Against::Previous, Some(sr.epoch_id))
        .await
        .unwrap();
    let new = results::comparisons_of(&mut c, s2.epoch_id, Against::Previous, None)
        .await
        .unwrap();
    assert_eq!(old.len(), 6);
    assert_eq!(new.len(), 6);
    assert!(new.iter().all(|x| x.other_epoch_id == s1.epoch_id));
    assert!(new.iter().all(|x| x.computed_in_epoch_id == s1.epoch_id));
    // The statuses alone (what the daemon reads of the previous epoch) come from the same,
    // latest set, in the same order; an epoch without such comparisons has none.
    let statuses = results::statuses_of(&mut c, s2.epoch_id, Against::Previous)
        .await
        .unwrap();
    let expected: Vec<_> = new
        .iter()
        .map(|x| {
            (
                x.field_id.clone(),
                results::parse_status(&x.status).unwrap(),
            )
        })
        .collect();
    assert_eq!(statuses, expected);
    assert!(
        results::statuses_of(&mut c, sr.epoch_id, Against::Previous)
            .await
            .unwrap()
            .is_empty()
    );
    // e1 is pushed 5 mm out, e2 is not: e2 against e1 shows the 5 mm going back in; against r
    // it shows none. Tolerance: 5σ of the offset difference, σ = 2 mm/sqrt(400 points)·sqrt(2).
    let tol = 5.0 * 0.002 / 400f64.sqrt() * 2f64.sqrt();
    for (o, n) in old.iter().zip(&new) {
        assert!(o.offset_m.unwrap().abs() < tol, "{o:?}");
        assert!((n.offset_m.unwrap() + 0.005).abs() < tol, "{n:?}");
    }
    drop(c);

    let rep = epoch_report(&store, "wall-d", EpochSel::Id(s2.epoch_id))
        .await
        .unwrap();
    assert_eq!(rep.previous.as_ref().unwrap().0, s1.epoch_id);

    // The trend series is in acquisition order: e1 (day 90) before e2 (day 180).
    let (_, reference, trends) = field_trends(&store, "wall-d", Metric::Offset, None)
        .await
        .unwrap();
    assert_eq!(reference, sr.epoch_id);
    for t in &trends {
        let order: Vec<i64> = t.series.iter().map(|s| s.0).collect();
        assert_eq!(order, vec![s1.epoch_id, s2.epoch_id], "{}", t.id);
        assert_eq!(t.stats.n, 2);
    }
}

#[tokio::test]
async fn rebaseline_records_a_new_reference_and_later_epochs_use_it() {
    let (_dir, store) = temp_store().await;
    let cfg = structure("wall-e", 2.0);
    let r = epoch(&SMALL, 1, still);
    let repaired = epoch(&SMALL, 2, pushed);
    let later = epoch(&SMALL, 3, pushed);
    let sr = put(&store, &cfg, &r, "r", 0).await;
    let sp = put(&store, &cfg, &repaired, "p", 30).await;
    let frame_before = store_support::frame_grid(&store, "wall-e").await;

    for (epoch_id, reason, what) in [
        (sp.epoch_id, "  ", "reason"),
        (999, "repairs", "no epoch 999"),
        (sr.epoch_id, "repairs", "already is the reference"),
    ] {
        let e = ingest::rebaseline(
            &store,
            "wall-e",
            epoch_id,
            reason,
            "tester",
            FailAt::never(),
        )
        .await
        .unwrap_err();
        assert!(e.to_string().contains(what), "{e}");
    }
    let (id, old) = ingest::rebaseline(
        &store,
        "wall-e",
        sp.epoch_id,
        "face repaired in May",
        "tester",
        FailAt::never(),
    )
    .await
    .unwrap();
    assert_eq!(old, Some(sr.epoch_id));

    let sl = put(&store, &cfg, &later, "l", 60).await;
    assert_eq!(sl.reference_epoch_id, sp.epoch_id);
    let mut c = store.conn().await.unwrap();
    // Both pushed epochs agree: against the new reference no field moved, where against the old
    // one each moved 5 mm. Tolerance: 5σ of an offset difference, 2 mm/sqrt(400)·sqrt(2).
    let tol = 5.0 * 0.002 / 400f64.sqrt() * 2f64.sqrt();
    let vs_new = results::comparisons_of(&mut c, sl.epoch_id, Against::Reference, None)
        .await
        .unwrap();
    assert_eq!(vs_new.len(), 6);
    for x in &vs_new {
        assert_eq!(x.other_epoch_id, sp.epoch_id);
        assert!(x.offset_m.unwrap().abs() < tol, "{x:?}");
    }
    let s = damwatch::store::structures::by_name(&mut c, "wall-e")
        .await
        .unwrap()
        .unwrap();
    assert_eq!(s.reference_epoch_id, Some(sp.epoch_id));
    let hist = damwatch::store::structures::rebaselines(&mut c, s.id)
        .await
        .unwrap();
    assert_eq!(hist.len(), 1);
    assert_eq!(hist[0].id, id);
    assert_eq!(hist[0].old_reference_epoch_id, Some(sr.epoch_id));
    assert_eq!(hist[0].reason, "face repaired in May");
    assert_eq!(hist[0].done_by, "tester");
    // History is kept: the repaired epoch's comparison with the old reference is still there.
    let kept = results::comparisons_of(&mut c, sp.epoch_id, Against::Reference, Some(sr.epoch_id))
        .await
        .unwrap();
    assert_eq!(kept.len(), 6);
    let e = epochs::by_id(&mut c, sl.epoch_id).await.unwrap().unwrap();
    assert_eq!(e.reference_epoch_id, Some(sp.epoch_id));
    drop(c);
    // The frame stays frozen.
    assert_eq!(
        store_support::frame_grid(&store, "wall-e").await,
        frame_before
    );
}

/// What the daemon does: the ingest, an alert, its event and an email, all in one transaction.
async fn ingest_with_alert(
    store: &damwatch::store::Store,
    cfg: &damwatch::config::StructureConfig,
    cloud: &MemoryCloud,
    tag: &str,
    days: i64,
    fail_at: FailAt,
) -> Result<IngestOutcome, IngestError> {
    let p = ingest::prepare(store, cfg, cloud, &meta(tag, days), None).await?;
    let mut tx: StoreTx = store.begin(fail_at).await?;
    let out = ingest::write(&mut tx, &p, 2).await?;
    if let IngestOutcome::Accepted(s) = &out {
        let structure_id = tx
            .structure_by_name(&cfg.name)
            .await?
            .map(|s| s.id)
            .unwrap();
        let now = damwatch::store::now();
        let alert = tx
            .insert_alert(&alerts::NewAlert {
                structure_id,
                field_id: "000_000".into(),
                rule_key: "offset>0.003:warning".into(),
                metric: "offset".into(),
                level: "warning".into(),
                state: "firing".into(),
                value: 0.005,
                consecutive: 1,
                epoch_id: Some(s.epoch_id),
                at: now.clone(),
            })
            .await?;
        let ev = tx
            .insert_alert_event(&alerts::NewAlertEvent {
                alert_id: alert,
                epoch_id: Some(s.epoch_id),
                from_state: None,
                to_state: "firing".into(),
                level: "warning".into(),
                value: 0.005,
                message: "offset 5 mm".into(),
                at: now.clone(),
            })
            .await?;
        let mail = tx
            .insert_outbox(&alerts::NewOutbox {
                structure_id: Some(structure_id),
                epoch_id: Some(s.epoch_id),
                message_id: format!("<{tag}@damwatch.test>"),
                recipients: vec!["engineer@dam.example.org".into()],
                subject: "warning".into(),
                body_text: "offset 5 mm".into(),
                body_html: None,
                at: now,
            })
            .await?;
        tx.link_outbox_event(mail, ev).await?;
    }
    tx.commit().await?;
    Ok(out)
}

/// Fails every statement of one ingest in turn and checks that nothing of it remains; then lets
/// it run and checks that all of it is there.
async fn all_or_nothing(
    store: &damwatch::store::Store,
    cfg: &damwatch::config::StructureConfig,
    cloud: &MemoryCloud,
    tag: &str,
    days: i64,
) -> IngestSummary {
    // Fail statement 0, 1, 2, ... until an attempt gets through all of its statements and
    // commits. The count is not known beforehand: the store keeps committed fits and series in
    // memory, so a later attempt may read less than the first.
    let before = counts(store).await;
    let mut statements = 0u64;
    let out = loop {
        match ingest_with_alert(store, cfg, cloud, tag, days, FailAt::at(statements)).await {
            Ok(out) => break out,
            Err(e) => {
                assert!(
                    matches!(e, IngestError::Store(StoreError::Injected(n)) if n == statements),
                    "statement {statements}: {e}"
                );
                assert_eq!(
                    counts(store).await,
                    before,
                    "statement {statements} left rows behind"
                );
            }
        }
        statements += 1;
        assert!(statements < 10_000, "the transaction never completes");
    };
    assert!(statements > 10, "only {statements} statements?");
    let after = counts(store).await;
    let s = accepted(out);
    let delta = |t: &str| {
        let get = |v: &Vec<(&str, i64)>| v.iter().find(|x| x.0 == t).unwrap().1;
        get(&after) - get(&before)
    };
    assert_eq!(delta("epochs"), 1);
    assert_eq!(delta("field_results"), 6);
    assert_eq!(delta("alerts"), 1);
    assert_eq!(delta("alert_events"), 1);
    assert_eq!(delta("outbox"), 1);
    assert_eq!(delta("outbox_events"), 1);
    let comparisons = if s.is_reference {
        0
    } else {
        6 * (1 + i64::from(s.previous_epoch_id.is_some()) + i64::from(s.next_epoch_id.is_some()))
    };
    assert_eq!(delta("comparisons"), comparisons);
    assert_eq!(
        delta("field_trends"),
        if s.is_reference { 0 } else { 6 },
        "a trend row per field (the five metrics side by side)"
    );
    eprintln!("{tag}: {statements} statements, each failed in turn");
    s
}

#[tokio::test]
async fn an_ingest_is_all_or_nothing_at_every_statement() {
    let (_dir, store) = temp_store().await;
    let cfg = structure("wall-f", 2.0);
    let r = epoch(&SMALL, 1, still);
    let e2 = epoch(&SMALL, 2, still);
    let e1 = epoch(&SMALL, 3, pushed);
    // The reference (frame frozen in the same transaction), a normal epoch, and a late older
    // one (which also writes the next epoch's new 'previous' comparison).
    let sr = all_or_nothing(&store, &cfg, &r, "r", 0).await;
    assert!(sr.is_reference);
    let s2 = all_or_nothing(&store, &cfg, &e2, "e2", 100).await;
    assert_eq!(s2.previous_epoch_id, Some(sr.epoch_id));
    let s1 = all_or_nothing(&store, &cfg, &e1, "e1", 50).await;
    assert_eq!(s1.next_epoch_id, Some(s2.epoch_id));

    // And the database file reopens with everything in it.
    let path = store.path().to_path_buf();
    store.close().await;
    let again = damwatch::store::Store::open(&path).await.unwrap();
    let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM epochs")
        .fetch_one(again.pool())
        .await
        .unwrap();
    assert_eq!(n, 3);
}

/// Epoch, field, against, other epoch, computed in, change N, angle, offset, significant.
type ComparisonDump = (
    i64,
    String,
    String,
    i64,
    i64,
    Option<f64>,
    Option<f64>,
    Option<f64>,
    bool,
);
/// Field, computed at, n, status, and four of the statistics.
type TrendDump = (
    String,
    i64,
    i64,
    String,
    Option<f64>,
    Option<f64>,
    Option<f64>,
    Option<f64>,
);

/// The store keeps committed fits and trend series in memory between transactions. A handle
/// that has seen every epoch must store exactly what a fresh handle (cold memo, everything read
/// from the database) stores, also when another handle wrote an epoch in between (the memo
/// must notice) and when a late, older epoch arrives.
#[tokio::test]
async fn the_in_memory_memo_stores_exactly_what_a_cold_store_stores() {
    let cfg = structure("wall-memo", 2.0);
    // (tag, days after t0, seed, deformation): the reference, three later epochs, one late
    // epoch older than the last two, one more after it.
    let tilt = |p: [f64; 3]| [0.0, 0.002 * p[2], 0.0];
    let plan: Vec<(&str, i64, u64, bool)> = vec![
        ("m0", 0, 10, false),
        ("m1", 30, 11, false),
        ("m2", 60, 12, true),
        ("m4", 120, 13, true),
        ("m3", 90, 14, true),
        ("m5", 150, 15, false),
        ("m6", 180, 16, true),
    ];
    let (_warm_dir, warm) = temp_store().await;
    let (cold_dir, _) = temp_store().await;
    let cold_path = cold_dir.path().join("cold.db");
    let other = damwatch::store::Store::open(&cold_path).await.unwrap();
    drop(other);
    for (k, (tag, days, seed, tilted)) in plan.iter().enumerate() {
        let cloud = if *tilted {
            epoch(&SMALL, *seed, tilt)
        } else {
            epoch(&SMALL, *seed, still)
        };
        if k == 4 {
            // Written through a second handle of the warm database: the warm handle's memo
            // has not seen it.
            let side = damwatch::store::Store::open(warm.path()).await.unwrap();
            put(&side, &cfg, &cloud, tag, *days).await;
            side.close().await;
        } else {
            put(&warm, &cfg, &cloud, tag, *days).await;
        }
        let cold = damwatch::store::Store::open(&cold_path).await.unwrap();
        put(&cold, &cfg, &cloud, tag, *days).await;
        cold.close().await;
    }
    let cold = damwatch::store::Store::open(&cold_path).await.unwrap();
    // Every stored number, without row ids and processing times.
    let dump = |store: damwatch::store::Store| async move {
        let cmp: Vec<ComparisonDump> = sqlx::query_as(
            "SELECT epoch_id, field_id, against, other_epoch_id, computed_in_epoch_id, \
                 change_n_m, angle_gon, offset_m, significant FROM comparisons \
                 ORDER BY epoch_id, against, other_epoch_id, field_id",
        )
        .fetch_all(store.pool())
        .await
        .unwrap();
        let tr: Vec<TrendDump> = sqlx::query_as(
            "SELECT field_id, computed_at_epoch_id, change_n_n, change_n_status, \
                 change_n_sen_slope_per_year, change_n_mk_p, tilt_v_sen_slope_per_year, \
                 offset_ols_slope_per_year FROM field_trends \
                 ORDER BY computed_at_epoch_id, field_id",
        )
        .fetch_all(store.pool())
        .await
        .unwrap();
        (cmp, tr)
    };
    let (wc, wt) = dump(warm.clone()).await;
    let (cc, ct) = dump(cold.clone()).await;
    assert_eq!(wc.len(), cc.len());
    assert!(!wc.is_empty() && !wt.is_empty());
    assert_eq!(
        wc, cc,
        "comparisons differ between the warm and the cold store"
    );
    assert_eq!(wt, ct, "trends differ between the warm and the cold store");
    // The last trend saw six epochs (every one after the reference) in both.
    let last = wt.iter().map(|t| t.1).max().unwrap();
    assert!(wt.iter().filter(|t| t.1 == last).all(|t| t.2 == 6));
}

/// The daemon evaluates its rules on the copy of the comparisons and trends a transaction kept
/// of what it wrote, instead of reading them back: that copy must be exactly what a read of the
/// rows returns, every number (NaN for NULL included), for every kind and every field.
#[tokio::test]
async fn written_copies_equal_what_a_read_of_the_rows_returns() {
    let cfg = structure("wall-copy", 2.0);
    let (_dir, store) = temp_store().await;
    let tilt = |p: [f64; 3]| [0.0, 0.002 * p[2], 0.0];
    // The reference's points are passed to the later epochs, so their changed fields get the
    // C2C detail (a histogram per field) and its copy is compared too.
    let reference = epoch(&SMALL, 20, still);
    for (k, (tag, days, tilted)) in [("c0", 0, false), ("c1", 30, true), ("c2", 60, true)]
        .iter()
        .enumerate()
    {
        let cloud = if *tilted {
            epoch(&SMALL, 20 + k as u64, tilt)
        } else {
            epoch(&SMALL, 20 + k as u64, still)
        };
        let reference_points: Option<&dyn damwatch::cloud::spill::Replay> =
            (k > 0).then_some(&reference as &dyn damwatch::cloud::spill::Replay);
        let p = ingest::prepare(&store, &cfg, &cloud, &meta(tag, *days), reference_points)
            .await
            .unwrap();
        let mut tx = store.begin(FailAt::never()).await.unwrap();
        tx.keep_written();
        let IngestOutcome::Accepted(s) = ingest::write(&mut tx, &p, 2).await.unwrap() else {
            panic!("{tag} not accepted");
        };
        if k > 0 {
            // Debug text compares NaN equal to NaN and shows every digit.
            let text = |v: &[damwatch::cluster::FieldComparison]| format!("{v:?}");
            for against in [Against::Reference, Against::Previous] {
                let kept_v = tx.take_written_comparisons(s.epoch_id, against).unwrap();
                // The tilted epochs changed against the reference, so their copy carries C2C
                // detail (histograms) too, and that is compared as well.
                if against == Against::Reference {
                    assert!(kept_v.iter().any(|c| c.c2c.is_some()), "{tag}: no C2C");
                }
                let kept = text(&kept_v);
                let rows = results::comparisons_of(tx.conn().unwrap(), s.epoch_id, against, None)
                    .await
                    .unwrap();
                let read: Vec<_> = rows.iter().map(|r| r.to_comparison().unwrap()).collect();
                assert_eq!(kept, text(&read), "{tag} {against:?}");
            }
            let srow = tx.structure_by_name("wall-copy").await.unwrap().unwrap();
            let kept = tx
                .take_written_trends(srow.id, s.reference_epoch_id)
                .unwrap();
            let ids: Vec<&str> = kept.iter().map(|t| t.field_id.as_str()).collect();
            let read = damwatch::store::trends::current_all(
                tx.conn().unwrap(),
                srow.id,
                s.reference_epoch_id,
                &ids,
            )
            .await
            .unwrap();
            assert_eq!(read.len(), kept.len() * 5);
            let mut kept_sorted = kept.clone();
            kept_sorted.sort_by(|a, b| a.field_id.cmp(&b.field_id));
            for (t, rows) in kept_sorted.iter().zip(read.chunks_exact(5)) {
                let stats: Vec<_> = rows.iter().map(|r| r.to_stats().unwrap()).collect();
                assert_eq!(format!("{:?}", t.stats), format!("{stats:?}"), "{tag}");
            }
        }
        tx.commit().await.unwrap();
    }
}
