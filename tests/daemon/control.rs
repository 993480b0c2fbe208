#![allow(clippy::unwrap_used, clippy::expect_used)]
//! A moved control field through the real `damwatch run` binary: the epoch is treated as
//! misregistered, so its deformation alert is held back and one data-quality email says why;
//! in the next epoch the control field is back and the same deformation fires normally.
//!
//! Wall of 5 × 3 fields (2 m); control field 000_000; rule `offset above 0.01 m`.
//! - epoch 1: 000_000 and 001_002 both 20 mm out: one email, "control fields moved", no
//!   deformation transition for 001_002 (states not advanced either).
//! - epoch 2: 000_000 back, 001_002 still 20 mm out: one email with 001_002 firing and the
//!   control alert resolved.
//!
//! Registration errors are configured (2 mm, 0.05 gon, 1σ) so that only real movement is
//! significant: a 20 mm offset is 10σ (χ² ≈ 100 > 7.81, the 3-dof 95 % level), while an unmoved
//! field's noise (offset σ ≈ 0.001 m / √1600 = 0.025 mm, tilt σ ≈ 0.003 gon, see daemon_wall)
//! contributes χ² ≈ (0.025/2)² + 2·(0.003/0.05)² < 0.01: a stable control field never counts as
//! moved by chance.

use crate::daemon_support;

use std::time::Duration;

use daemon_support::{Site, SiteConfig, drop_epoch, eml_files, header, moved_rule, plain, wall};

/// Movement of the moved fields, metres (twice the rule's 10 mm limit).
const MOVE_M: f64 = 0.020;

#[test]
fn a_moved_control_field_holds_back_deformation_alerts_with_one_data_quality_email() {
    let test = "a_moved_control_field_holds_back_deformation_alerts_with_one_data_quality_email";
    let Some(site) = Site::new(test, &wall(0, &[])) else {
        return;
    };
    let cfg = site.write_config(&SiteConfig {
        structure: "registration_m = 0.002\nregistration_gon = 0.05\ncontrol_fields = [\"000_000\"]\n",
        rules: moved_rule(None),
        ..SiteConfig::default()
    });
    let (drop, outbox, db) = (&site.drop, &site.outbox, &site.db);
    let mut d = site.start_with_reference(&cfg);

    // Epoch 1: the control field moved with the deforming one.
    drop_epoch(drop, &wall(1, &[("000_000", MOVE_M), ("001_002", MOVE_M)]));
    d.wait_for(Duration::from_secs(60), "epoch 1 not reported", || {
        site.accepted() == 2 && eml_files(outbox).len() == 1
    });
    let e1: String = db.rows("SELECT MAX(id) FROM epochs")[0][0].clone();
    let m1 = &eml_files(outbox)[0];
    let s1 = header(m1, "Subject");
    assert!(s1.contains("control fields moved"), "{s1}");
    assert!(
        !s1.contains("firing"),
        "no deformation in the subject: {s1}"
    );
    let t1 = plain(m1);
    assert!(t1.contains("held back"), "{t1}");
    assert!(
        t1.contains("000_000"),
        "names the moved control field: {t1}"
    );
    assert!(
        !t1.contains("001_002"),
        "the held-back deformation field is not reported: {t1}"
    );
    // Only the data-quality transition was stored for epoch 1: nothing for field 001_002.
    let alerts1: Vec<String> = db
        .rows(
            "SELECT json_extract(transition_json, '$.alert') FROM alert_transitions \
             WHERE epoch_id = (SELECT MAX(id) FROM epochs)",
        )
        .into_iter()
        .map(|r| r[0].clone())
        .collect();
    assert_eq!(alerts1, ["system:control_moved"], "epoch {e1}");

    // Epoch 2: control back in place, 001_002 still out: the deformation fires now.
    drop_epoch(drop, &wall(2, &[("001_002", MOVE_M)]));
    d.wait_for(Duration::from_secs(60), "epoch 2 not reported", || {
        site.accepted() == 3 && eml_files(outbox).len() == 2
    });
    d.stop_ok();
    let mails = eml_files(outbox);
    assert_eq!(mails.len(), 2);
    let m2 = mails
        .iter()
        .find(|m| !header(m, "Subject").contains("control fields moved"))
        .unwrap_or_else(|| panic!("no second email distinct from the first"));
    let s2 = header(m2, "Subject");
    assert!(s2.contains("1 field firing"), "{s2}");
    let t2 = plain(m2);
    assert!(t2.contains("001_002"), "{t2}");
    assert!(t2.contains("control fields are stable again"), "{t2}");
    let kinds = db.latest_transitions();
    assert!(
        kinds.contains(&("moved".to_string(), "firing".to_string())),
        "{kinds:?}"
    );
    assert!(
        kinds.contains(&("system:control_moved".to_string(), "resolved".to_string())),
        "{kinds:?}"
    );
}
