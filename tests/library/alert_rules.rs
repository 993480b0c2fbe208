#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The alert state machine over sequences of epochs: persistence, min_duration, hysteresis,
//! escalation, resolution, reminders, acknowledgement, silences, step and trend rules,
//! significance, unusable fields, control-field hold-back and overdue structures.
//!
//! Inputs are built by hand (comparisons and trend statistics with chosen numbers), so every
//! expected transition follows from the rule definitions, not from the code's output.

use std::collections::BTreeMap;

use chrono::{DateTime, TimeDelta, Utc};
use damwatch::alert::rules::{
    Ack, AlertState, BackupAge, DiskSpace, EpochInput, EpochOutcome, Evaluation, FieldInput, Level,
    Metric, Phase, RuleConfig, RuleMetric, SYSTEM_BACKUP_STALE, SYSTEM_CONTROL_MOVED,
    SYSTEM_DISK_LOW, SYSTEM_EPOCH_FAILED, SYSTEM_FIELD_UNUSABLE, SYSTEM_IMPLAUSIBLE_CHANGE,
    SYSTEM_OVERDUE, SYSTEM_TMP_LOW, Silence, StructureRules, TickMeasures, Transition,
    TransitionKind, acknowledge, evaluate, tick, tick_measured, validate_rules,
};
use damwatch::cluster::{FieldComparison, FieldStatus};
use damwatch::trend::{TrendStats, TrendStatus};

const S: &str = "klimkowka-downstream";

fn t0() -> DateTime<Utc> {
    DateTime::parse_from_rfc3339("2026-01-05T08:00:00Z")
        .unwrap()
        .to_utc()
}

fn day(d: i64) -> DateTime<Utc> {
    t0() + TimeDelta::days(d)
}

fn rule(metric: &str, level: Level, above: f64) -> RuleConfig {
    RuleConfig {
        name: None,
        metric: metric.into(),
        level,
        above,
        clear_below: None,
        persistence: None,
        min_duration: None,
        require_significant: false,
        max_p: None,
        min_epochs: None,
        repeat_every: None,
    }
}

fn rules(cfgs: &[RuleConfig]) -> StructureRules {
    StructureRules {
        structure: S.into(),
        rules: validate_rules(cfgs, "structure[0]").unwrap(),
        control_fields: vec![],
        expect_every: None,
        implausible_level: Level::Alarm,
        unusable_level: Level::Warning,
    }
}

/// A usable comparison with the given change N (metres) and offset (metres); the angle and tilts
/// are small and never over the limits used here.
fn cmp(id: &str, change_n_m: f64, offset_m: f64, significant: bool) -> FieldComparison {
    FieldComparison {
        id: id.into(),
        status: FieldStatus::Ok,
        reason: String::new(),
        angle_gon: 0.001,
        tilt_u_gon: 0.001,
        tilt_v_gon: 0.0,
        centroid_distance_m: offset_m.abs(),
        offset_m,
        change_n_m,
        diagonal_m: 7.07,
        sigma_tilt_u_gon: 0.001,
        sigma_tilt_v_gon: 0.001,
        sigma_offset_m: 0.001,
        lod95_change_n_m: 0.004,
        chi2: if significant { 50.0 } else { 1.0 },
        significant,
        c2c: None,
    }
}

fn field(id: &str, change_n_m: f64) -> FieldInput {
    FieldInput {
        field: id.into(),
        previous_status: Some(FieldStatus::Ok),
        vs_reference: cmp(id, change_n_m, change_n_m, true),
        vs_previous: None,
        trends: BTreeMap::new(),
    }
}

fn epoch(id: i64, at: DateTime<Utc>, fields: Vec<FieldInput>) -> EpochInput {
    EpochInput {
        epoch_id: id,
        acquired_at: at,
        outcome: EpochOutcome::Accepted,
        fields,
    }
}

/// Runs a sequence of epochs (each evaluated at its acquisition time), returning every
/// evaluation in order.
fn run(r: &StructureRules, epochs: &[EpochInput]) -> Vec<Evaluation> {
    let mut states: Vec<AlertState> = Vec::new();
    let mut out = Vec::new();
    for e in epochs {
        let ev = evaluate(r, &states, e, &[], e.acquired_at);
        states = ev.states.clone();
        out.push(ev);
    }
    out
}

fn kinds(ev: &Evaluation) -> Vec<(Option<&str>, &str, TransitionKind)> {
    ev.transitions
        .iter()
        .map(|t| (t.field.as_deref(), t.alert.as_str(), t.kind))
        .collect()
}

fn state<'a>(ev: &'a Evaluation, field: Option<&str>, alert: &str) -> &'a AlertState {
    ev.states
        .iter()
        .find(|s| s.field.as_deref() == field && s.alert == alert)
        .unwrap_or_else(|| panic!("no state {field:?} {alert}"))
}

fn notified(ev: &Evaluation) -> Vec<&Transition> {
    ev.transitions.iter().filter(|t| t.notify).collect()
}

const W: &str = "warning:change_n";
const A: &str = "alarm:change_n";

/// The time-driven checks with the disk and temporary-directory measurements only.
fn tick_with(
    rules: &StructureRules,
    previous: &[AlertState],
    last_accepted_at: Option<DateTime<Utc>>,
    silences: &[Silence],
    now: DateTime<Utc>,
    disk: Option<DiskSpace>,
    tmp: Option<(&std::path::Path, DiskSpace)>,
) -> Evaluation {
    tick_measured(
        rules,
        previous,
        last_accepted_at,
        silences,
        now,
        &TickMeasures {
            disk,
            tmp,
            ..TickMeasures::default()
        },
    )
}

#[test]
fn persistence_needs_consecutive_epochs_over_the_limit() {
    let mut c = rule("change_n", Level::Warning, 0.030);
    c.persistence = Some(2);
    let r = rules(&[c]);
    let ev = run(
        &r,
        &[
            epoch(1, day(0), vec![field("f", 0.040)]),
            epoch(2, day(7), vec![field("f", 0.010)]),
            epoch(3, day(14), vec![field("f", 0.040)]),
            epoch(4, day(21), vec![field("f", 0.045)]),
        ],
    );
    use TransitionKind::*;
    assert_eq!(kinds(&ev[0]), [(Some("f"), W, Pending)]);
    // The dip under the limit breaks the streak before it fires.
    assert_eq!(kinds(&ev[1]), [(Some("f"), W, Cancelled)]);
    assert_eq!(kinds(&ev[2]), [(Some("f"), W, Pending)]);
    assert_eq!(kinds(&ev[3]), [(Some("f"), W, Firing)]);
    assert!(ev[3].transitions[0].notify);
    assert!(ev[0..3].iter().all(|e| notified(e).is_empty()));
    assert_eq!(state(&ev[3], Some("f"), W).over_count, 2);
    assert_eq!(state(&ev[3], Some("f"), W).first_over_at, Some(day(14)));
}

#[test]
fn min_duration_is_measured_from_the_first_acquisition_over_the_limit() {
    let mut c = rule("change_n", Level::Warning, 0.030);
    c.min_duration = Some("30d".into());
    let r = rules(&[c]);
    // Epochs 10 days apart: 0, 10, 20 days since the first are < 30 d; day 30 reaches it.
    let ev = run(
        &r,
        &[
            epoch(1, day(0), vec![field("f", 0.040)]),
            epoch(2, day(10), vec![field("f", 0.040)]),
            epoch(3, day(20), vec![field("f", 0.040)]),
            epoch(4, day(30), vec![field("f", 0.040)]),
        ],
    );
    assert_eq!(kinds(&ev[0]), [(Some("f"), W, TransitionKind::Pending)]);
    assert!(ev[1].transitions.is_empty());
    assert!(ev[2].transitions.is_empty());
    assert_eq!(state(&ev[2], Some("f"), W).phase, Phase::Pending);
    assert_eq!(kinds(&ev[3]), [(Some("f"), W, TransitionKind::Firing)]);
}

#[test]
fn hysteresis_keeps_firing_between_clear_below_and_above_then_resolves() {
    let mut c = rule("change_n", Level::Warning, 0.030);
    c.clear_below = Some(0.025);
    let r = rules(&[c]);
    let ev = run(
        &r,
        &[
            epoch(1, day(0), vec![field("f", 0.040)]),
            epoch(2, day(7), vec![field("f", 0.027)]),
            epoch(3, day(14), vec![field("f", 0.026)]),
            epoch(4, day(21), vec![field("f", 0.024)]),
            epoch(5, day(28), vec![field("f", 0.028)]),
        ],
    );
    assert_eq!(kinds(&ev[0]), [(Some("f"), W, TransitionKind::Firing)]);
    assert!(ev[1].transitions.is_empty());
    assert!(ev[2].transitions.is_empty());
    assert_eq!(state(&ev[2], Some("f"), W).phase, Phase::Firing);
    assert_eq!(kinds(&ev[3]), [(Some("f"), W, TransitionKind::Resolved)]);
    assert!(ev[3].transitions[0].notify);
    // Resolved, and 0.028 is under `above`: nothing starts again.
    assert!(ev[4].transitions.is_empty());
    assert_eq!(state(&ev[4], Some("f"), W).phase, Phase::Resolved);
}

#[test]
fn an_alarm_over_a_firing_warning_is_an_escalation() {
    let r = rules(&[
        rule("change_n", Level::Warning, 0.030),
        rule("change_n", Level::Alarm, 0.050),
        rule("angle", Level::Warning, 0.5),
    ]);
    let ev = run(
        &r,
        &[
            epoch(1, day(0), vec![field("f", 0.040), field("g", 0.060)]),
            epoch(2, day(7), vec![field("f", 0.060), field("g", 0.060)]),
            epoch(3, day(14), vec![field("f", 0.040), field("g", 0.010)]),
        ],
    );
    use TransitionKind::*;
    // g jumps over both limits at once: two new firings, no escalation (nothing was firing).
    assert_eq!(
        kinds(&ev[0]),
        [
            (Some("f"), W, Firing),
            (Some("g"), W, Firing),
            (Some("g"), A, Firing)
        ]
    );
    // f's warning was firing before: its alarm is an escalation, notified.
    assert_eq!(kinds(&ev[1]), [(Some("f"), A, Escalated)]);
    assert!(ev[1].transitions[0].notify);
    assert_eq!(state(&ev[1], Some("f"), W).phase, Phase::Firing);
    // Back to 0.040: the alarm resolves, the warning keeps firing; g resolves both.
    assert_eq!(
        kinds(&ev[2]),
        [
            (Some("f"), A, Resolved),
            (Some("g"), W, Resolved),
            (Some("g"), A, Resolved)
        ]
    );
    assert_eq!(state(&ev[2], Some("f"), W).phase, Phase::Firing);
}

fn firing_setup(repeat: Option<&str>) -> (StructureRules, Vec<AlertState>) {
    let mut w = rule("change_n", Level::Warning, 0.030);
    w.repeat_every = repeat.map(str::to_string);
    let mut a = rule("change_n", Level::Alarm, 0.050);
    a.repeat_every = repeat.map(str::to_string);
    let r = rules(&[w, a]);
    let ev = run(&r, &[epoch(1, day(0), vec![field("f", 0.040)])]);
    assert_eq!(kinds(&ev[0]), [(Some("f"), W, TransitionKind::Firing)]);
    (r, ev[0].states.clone())
}

#[test]
fn reminders_come_every_repeat_every_while_firing() {
    let (r, states) = firing_setup(Some("1d"));
    let h = |hours: i64| day(0) + TimeDelta::hours(hours);
    let ev = tick(&r, &states, Some(day(0)), &[], h(12));
    assert!(ev.transitions.is_empty(), "12 h < 1 d");
    let ev = tick(&r, &ev.states, Some(day(0)), &[], h(24));
    assert_eq!(kinds(&ev), [(Some("f"), W, TransitionKind::Reminder)]);
    assert!(ev.transitions[0].notify);
    // The reminder restarts the clock.
    let ev = tick(&r, &ev.states, Some(day(0)), &[], h(30));
    assert!(ev.transitions.is_empty());
    let ev = tick(&r, &ev.states, Some(day(0)), &[], h(48));
    assert_eq!(kinds(&ev), [(Some("f"), W, TransitionKind::Reminder)]);

    // Escalated to alarm: only the alarm is reminded, not the warning under it.
    let esc = evaluate(
        &r,
        &ev.states,
        &epoch(2, h(50), vec![field("f", 0.06)]),
        &[],
        h(50),
    );
    assert_eq!(kinds(&esc), [(Some("f"), A, TransitionKind::Escalated)]);
    let ev = tick(&r, &esc.states, Some(h(50)), &[], h(50 + 24));
    assert_eq!(kinds(&ev), [(Some("f"), A, TransitionKind::Reminder)]);
}

#[test]
fn backup_stale_fires_after_one_and_a_half_intervals_and_the_next_backup_resolves_it() {
    let r = rules(&[]);
    let at = |h: i64| day(0) + TimeDelta::hours(h);
    let every = TimeDelta::days(1);
    let check = |states: &[AlertState], now_h: i64, last_h: Option<i64>| {
        tick_measured(
            &r,
            states,
            Some(at(now_h)),
            &[],
            at(now_h),
            &TickMeasures {
                backup: Some(BackupAge {
                    last: last_h.map(at),
                    since: at(0),
                    every,
                }),
                ..TickMeasures::default()
            },
        )
    };
    // No backup yet: quiet for 1.5 days from when the structure was first watched, then fired.
    assert!(check(&[], 36, None).transitions.is_empty());
    let ev = check(&[], 37, None);
    assert_eq!(
        kinds(&ev),
        [(None, SYSTEM_BACKUP_STALE, TransitionKind::Firing)]
    );
    assert!(ev.transitions[0].notify);
    assert!(
        ev.transitions[0]
            .message
            .contains("no database backup is recorded"),
        "{}",
        ev.transitions[0].message
    );
    // Still none: no new transition (reminders only with a rule's repeat_every).
    let ev = check(&ev.states, 40, None);
    assert!(ev.transitions.is_empty());
    assert_eq!(state(&ev, None, SYSTEM_BACKUP_STALE).phase, Phase::Firing);
    // A backup at 41 h: resolved.
    let ev = check(&ev.states, 42, Some(41));
    assert_eq!(
        kinds(&ev),
        [(None, SYSTEM_BACKUP_STALE, TransitionKind::Resolved)]
    );
    // Daily backups keep it quiet; one that stops fires 36 h after the last, naming it.
    let ev = check(&ev.states, 41 + 36, Some(41));
    assert!(ev.transitions.is_empty());
    let ev = check(&ev.states, 41 + 37, Some(41));
    assert_eq!(
        kinds(&ev),
        [(None, SYSTEM_BACKUP_STALE, TransitionKind::Firing)]
    );
    assert!(
        ev.transitions[0]
            .message
            .contains("the last database backup was written"),
        "{}",
        ev.transitions[0].message
    );
    // Without the check (no backup_every), nothing.
    let ev = tick_measured(
        &r,
        &[],
        Some(at(100)),
        &[],
        at(100),
        &TickMeasures::default(),
    );
    assert!(ev.transitions.is_empty());
}

#[test]
fn disk_low_fires_below_the_need_and_resolves_only_at_half_as_much_again() {
    let r = rules(&[]);
    let gib: u64 = 1 << 30;
    let disk = |free_gib: f64| {
        Some(DiskSpace {
            free_bytes: (free_gib * gib as f64) as u64,
            needed_bytes: 2 * gib,
        })
    };
    let at = |h: i64| day(0) + TimeDelta::hours(h);
    let ev = tick_with(&r, &[], Some(day(0)), &[], at(1), disk(1.9), None);
    assert_eq!(
        kinds(&ev),
        [(None, SYSTEM_DISK_LOW, TransitionKind::Firing)]
    );
    assert!(ev.transitions[0].notify);
    assert!(
        ev.transitions[0].message.contains("1945 MiB free"),
        "{}",
        ev.transitions[0].message
    );
    // Still low, or back above the need but below 1.5 × it: no new transition.
    let ev = tick_with(&r, &ev.states, Some(day(0)), &[], at(2), disk(1.0), None);
    assert!(ev.transitions.is_empty());
    let ev = tick_with(&r, &ev.states, Some(day(0)), &[], at(3), disk(2.9), None);
    assert!(ev.transitions.is_empty());
    assert_eq!(state(&ev, None, SYSTEM_DISK_LOW).phase, Phase::Firing);
    let ev = tick_with(&r, &ev.states, Some(day(0)), &[], at(4), disk(3.0), None);
    assert_eq!(
        kinds(&ev),
        [(None, SYSTEM_DISK_LOW, TransitionKind::Resolved)]
    );
    // Without a measurement nothing changes, and enough space never fires.
    let ev = tick_with(&r, &ev.states, Some(day(0)), &[], at(5), None, None);
    assert!(ev.transitions.is_empty());
    let ev = tick_with(&r, &[], Some(day(0)), &[], at(6), disk(2.0), None);
    assert!(ev.transitions.is_empty());
}

#[test]
fn tmp_low_fires_and_resolves_on_its_own_beside_disk_low() {
    let r = rules(&[]);
    let gib: u64 = 1 << 30;
    let space = |free_gib: f64| DiskSpace {
        free_bytes: (free_gib * gib as f64) as u64,
        needed_bytes: 2 * gib,
    };
    let dir = std::path::Path::new("/var/tmp");
    let at = |h: i64| day(0) + TimeDelta::hours(h);
    // The database's disk is fine, the temporary directory is not: only tmp_low, naming it.
    let ev = tick_with(
        &r,
        &[],
        Some(day(0)),
        &[],
        at(1),
        Some(space(10.0)),
        Some((dir, space(1.0))),
    );
    assert_eq!(kinds(&ev), [(None, SYSTEM_TMP_LOW, TransitionKind::Firing)]);
    let m = &ev.transitions[0].message;
    assert!(
        m.contains("temporary directory /var/tmp has 1024 MiB free") && m.contains("2048 MiB"),
        "{m}"
    );
    // Then the database's disk runs low too: its own alert, tmp_low unchanged.
    let ev = tick_with(
        &r,
        &ev.states,
        Some(day(0)),
        &[],
        at(2),
        Some(space(1.0)),
        Some((dir, space(1.0))),
    );
    assert_eq!(
        kinds(&ev),
        [(None, SYSTEM_DISK_LOW, TransitionKind::Firing)]
    );
    // Room again in the temporary directory (1.5 × the need): tmp_low resolves, disk_low stays.
    let ev = tick_with(
        &r,
        &ev.states,
        Some(day(0)),
        &[],
        at(3),
        Some(space(1.0)),
        Some((dir, space(3.0))),
    );
    assert_eq!(
        kinds(&ev),
        [(None, SYSTEM_TMP_LOW, TransitionKind::Resolved)]
    );
    assert_eq!(state(&ev, None, SYSTEM_DISK_LOW).phase, Phase::Firing);
}

#[test]
fn no_repeat_every_means_no_reminders() {
    let (r, states) = firing_setup(None);
    let ev = tick(&r, &states, Some(day(0)), &[], day(100));
    assert!(ev.transitions.is_empty());
}

#[test]
fn acknowledgement_stops_reminders_until_the_alert_fires_again() {
    let (r, states) = firing_setup(Some("1d"));
    let st = states.iter().find(|s| s.alert == W).unwrap();
    let ack = Ack {
        who: "eng".into(),
        at: day(0) + TimeDelta::hours(2),
        note: "inspected, drainage works planned".into(),
    };
    let (acked, t) = acknowledge(st, ack.clone()).unwrap();
    assert_eq!(t.kind, TransitionKind::Acknowledged);
    assert!(!t.notify);
    assert_eq!(acked.acknowledged, Some(ack));
    let states: Vec<AlertState> = states
        .iter()
        .map(|s| {
            if s.alert == W {
                acked.clone()
            } else {
                s.clone()
            }
        })
        .collect();
    let ev = tick(&r, &states, Some(day(0)), &[], day(5));
    assert!(ev.transitions.is_empty(), "acknowledged: no reminder");

    // Resolution clears the acknowledgement: the next firing is reminded again.
    let ev = evaluate(
        &r,
        &ev.states,
        &epoch(2, day(6), vec![field("f", 0.0)]),
        &[],
        day(6),
    );
    assert_eq!(kinds(&ev), [(Some("f"), W, TransitionKind::Resolved)]);
    assert_eq!(state(&ev, Some("f"), W).acknowledged, None);
    let ev = evaluate(
        &r,
        &ev.states,
        &epoch(3, day(7), vec![field("f", 0.04)]),
        &[],
        day(7),
    );
    assert_eq!(kinds(&ev), [(Some("f"), W, TransitionKind::Firing)]);
    let ev = tick(&r, &ev.states, Some(day(7)), &[], day(8));
    assert_eq!(kinds(&ev), [(Some("f"), W, TransitionKind::Reminder)]);

    // Nothing to acknowledge on a resolved alert.
    let resolved = AlertState {
        phase: Phase::Resolved,
        ..state(&ev, Some("f"), W).clone()
    };
    assert!(acknowledge(&resolved, ack_now()).is_err());
}

fn ack_now() -> Ack {
    Ack {
        who: "x".into(),
        at: day(0),
        note: String::new(),
    }
}

#[test]
fn a_silence_records_but_does_not_notify_and_the_firing_is_told_when_it_ends() {
    let r = rules(&[
        rule("change_n", Level::Warning, 0.030),
        rule("offset", Level::Warning, 0.030),
    ]);
    let silence = Silence {
        structure: S.into(),
        field: Some("f".into()),
        metric: Some(RuleMetric::Reference(Metric::ChangeN)),
        from: day(-1),
        until: day(3),
        who: "eng".into(),
        reason: "drain repair".into(),
    };
    let e1 = epoch(1, day(0), vec![field("f", 0.040)]);
    let ev = evaluate(&r, &[], &e1, std::slice::from_ref(&silence), day(0));
    // Both rules fire (offset = change N here); only the change_n one is silenced.
    assert_eq!(
        kinds(&ev),
        [
            (Some("f"), W, TransitionKind::Firing),
            (Some("f"), "warning:offset", TransitionKind::Firing)
        ]
    );
    let [cn, off] = &ev.transitions[..] else {
        panic!()
    };
    assert!(!cn.notify);
    assert_eq!(cn.silenced_by.as_deref(), Some("eng: drain repair"));
    assert!(off.notify);
    assert_eq!(state(&ev, Some("f"), W).phase, Phase::Firing);
    assert_eq!(state(&ev, Some("f"), W).last_notified_at, None);

    // Still silenced: no reminder. After the silence: one reminder (it was never told), then
    // none (no repeat_every).
    let ev = tick(
        &r,
        &ev.states,
        Some(day(0)),
        std::slice::from_ref(&silence),
        day(2),
    );
    assert!(ev.transitions.is_empty());
    let ev = tick(
        &r,
        &ev.states,
        Some(day(0)),
        std::slice::from_ref(&silence),
        day(3),
    );
    assert_eq!(kinds(&ev), [(Some("f"), W, TransitionKind::Reminder)]);
    assert!(ev.transitions[0].notify);
    let ev = tick(&r, &ev.states, Some(day(0)), &[silence], day(4));
    assert!(ev.transitions.is_empty());
}

#[test]
fn step_rules_compare_with_the_previous_epoch_by_magnitude() {
    let r = rules(&[rule("step:offset", Level::Warning, 0.010)]);
    let mut f = field("f", 0.0);
    // No previous epoch: nothing to say.
    let ev = evaluate(&r, &[], &epoch(1, day(0), vec![f.clone()]), &[], day(0));
    assert!(ev.transitions.is_empty() && ev.states.is_empty());
    // 8 mm outward since last time: under 10 mm.
    f.vs_previous = Some(cmp("f", 0.008, 0.008, true));
    let ev = evaluate(
        &r,
        &ev.states,
        &epoch(2, day(7), vec![f.clone()]),
        &[],
        day(7),
    );
    assert!(ev.transitions.is_empty());
    // 15 mm inward: |−0.015| > 0.010 fires (signed metric compared by magnitude).
    f.vs_previous = Some(cmp("f", 0.015, -0.015, true));
    let ev = evaluate(
        &r,
        &ev.states,
        &epoch(3, day(14), vec![f.clone()]),
        &[],
        day(14),
    );
    assert_eq!(
        kinds(&ev),
        [(Some("f"), "warning:step:offset", TransitionKind::Firing)]
    );
    let t = &ev.transitions[0];
    assert_eq!(t.value, Some(0.015));
    assert_eq!(t.metric, Some(RuleMetric::Step(Metric::Offset)));
}

fn trend(n: usize, slope: f64, p: f64) -> TrendStats {
    TrendStats {
        status: if n >= damwatch::trend::MIN_EPOCHS {
            TrendStatus::Ok
        } else {
            TrendStatus::InsufficientData
        },
        n,
        sen_slope_per_year: slope,
        sen_intercept: 0.0,
        sen_ci_per_year: [slope - 0.001, slope + 0.001],
        mk_s: 10.0,
        mk_var_s: 20.0,
        mk_z: 2.0,
        mk_p: p,
        kendall_tau: 0.8,
        ols_slope_per_year: slope,
        ols_intercept: 0.0,
        ols_se_per_year: 0.001,
    }
}

#[test]
fn trend_rules_need_p_and_enough_epochs() {
    let mut off = rule("trend:offset", Level::Alarm, 0.005);
    off.max_p = Some(0.05);
    off.min_epochs = Some(6);
    let cn = rule("trend:change_n", Level::Warning, 0.005);
    let r = rules(&[off, cn]);
    let with = |t_off: TrendStats, t_cn: TrendStats| {
        let mut f = field("f", 0.0);
        f.trends.insert(Metric::Offset, t_off);
        f.trends.insert(Metric::ChangeN, t_cn);
        f
    };
    let mut states = Vec::new();
    let mut step = |f: FieldInput, id: i64| {
        let ev = evaluate(&r, &states, &epoch(id, day(id), vec![f]), &[], day(id));
        states = ev.states.clone();
        ev
    };
    // 5 epochs < min_epochs 6: no statement, even with a steep slope and a small p.
    let ev = step(with(trend(5, -0.02, 0.01), trend(5, 0.0, 1.0)), 1);
    assert!(ev.transitions.is_empty());
    // 6 epochs, |−8 mm/year| > 5 mm/year, but p = 0.2 > max_p: not a trend.
    let ev = step(with(trend(6, -0.008, 0.2), trend(6, 0.0, 1.0)), 2);
    assert!(ev.transitions.is_empty());
    // p = 0.01: fires. The change-N trend is decreasing (−10 mm/year, recovery): not over.
    let ev = step(with(trend(7, -0.008, 0.01), trend(7, -0.010, 0.001)), 3);
    assert_eq!(
        kinds(&ev),
        [(Some("f"), "alarm:trend:offset", TransitionKind::Firing)]
    );
    assert_eq!(ev.transitions[0].value, Some(0.008));
}

#[test]
fn require_significant_ignores_changes_within_the_level_of_detection() {
    let mut c = rule("change_n", Level::Warning, 0.030);
    c.require_significant = true;
    let r = rules(&[c]);
    let mut f = field("f", 0.040);
    f.vs_reference.significant = false;
    let ev = evaluate(&r, &[], &epoch(1, day(0), vec![f.clone()]), &[], day(0));
    assert!(ev.transitions.is_empty() && ev.states.is_empty());
    f.vs_reference.significant = true;
    let ev = evaluate(&r, &ev.states, &epoch(2, day(7), vec![f]), &[], day(7));
    assert_eq!(kinds(&ev), [(Some("f"), W, TransitionKind::Firing)]);
}

#[test]
fn unusable_fields_raise_no_deformation_alert_and_keep_their_state() {
    let r = rules(&[rule("change_n", Level::Warning, 0.030)]);
    // As `compare_field` returns a field one of whose fits is unusable: nothing computed.
    let bad = |status: FieldStatus, prev: FieldStatus| {
        let mut f = field("f", 0.5);
        f.vs_reference =
            FieldComparison::empty("f".into(), status, "current: fill 0.31 < 0.75".into(), 7.07);
        f.previous_status = Some(prev);
        f
    };
    // Never usable (rejected in the previous epoch too): nothing at all.
    let ev = evaluate(
        &r,
        &[],
        &epoch(
            1,
            day(0),
            vec![bad(FieldStatus::Rejected, FieldStatus::Rejected)],
        ),
        &[],
        day(0),
    );
    assert!(ev.transitions.is_empty() && ev.states.is_empty());

    // Firing, then the field loses its data: the firing stays (no data is no resolution) and
    // the loss is reported once as a system alert.
    let ev = evaluate(
        &r,
        &[],
        &epoch(2, day(7), vec![field("f", 0.040)]),
        &[],
        day(7),
    );
    assert_eq!(kinds(&ev), [(Some("f"), W, TransitionKind::Firing)]);
    let ev = evaluate(
        &r,
        &ev.states,
        &epoch(3, day(14), vec![bad(FieldStatus::NoData, FieldStatus::Ok)]),
        &[],
        day(14),
    );
    assert_eq!(
        kinds(&ev),
        [(Some("f"), SYSTEM_FIELD_UNUSABLE, TransitionKind::Firing)]
    );
    assert!(ev.transitions[0].notify);
    assert!(ev.transitions[0].message.contains("no_data"));
    assert_eq!(state(&ev, Some("f"), W).phase, Phase::Firing);
    assert_eq!(state(&ev, Some("f"), W).last_epoch_id, Some(2));
    // Still unusable: nothing new. Usable again and under the limit: both resolve.
    let ev = evaluate(
        &r,
        &ev.states,
        &epoch(
            4,
            day(21),
            vec![bad(FieldStatus::Error, FieldStatus::NoData)],
        ),
        &[],
        day(21),
    );
    assert!(ev.transitions.is_empty());
    let mut ok = field("f", 0.0);
    ok.previous_status = Some(FieldStatus::Error);
    let ev = evaluate(&r, &ev.states, &epoch(5, day(28), vec![ok]), &[], day(28));
    assert_eq!(
        kinds(&ev),
        [
            (Some("f"), SYSTEM_FIELD_UNUSABLE, TransitionKind::Resolved),
            (Some("f"), W, TransitionKind::Resolved)
        ]
    );
}

#[test]
fn moved_control_fields_hold_back_the_epoch_with_one_data_quality_alert() {
    let mut r = rules(&[
        rule("change_n", Level::Warning, 0.030),
        rule("change_n", Level::Alarm, 0.050),
    ]);
    r.control_fields = vec!["000_000".into()];
    let mut control = field("000_000", 0.004);
    control.vs_reference.significant = false;
    // Epoch 1: a firing warning on f, control stable.
    let ev = evaluate(
        &r,
        &[],
        &epoch(1, day(0), vec![control.clone(), field("f", 0.04)]),
        &[],
        day(0),
    );
    assert_eq!(kinds(&ev), [(Some("f"), W, TransitionKind::Firing)]);
    let before = ev.states.clone();

    // Epoch 2: misregistered: the control field's change is over a rule's limit, and every
    // field seems to move. One alert instead of ten; deformation states untouched.
    let mut moved = field("000_000", 0.04);
    moved.vs_reference.significant = true;
    let mut fields = vec![moved.clone()];
    fields.extend((0..9).map(|i| field(&format!("g{i}"), 0.06)));
    fields.push(field("f", 0.0));
    let ev = evaluate(&r, &before, &epoch(2, day(7), fields), &[], day(7));
    assert_eq!(
        kinds(&ev),
        [(None, SYSTEM_CONTROL_MOVED, TransitionKind::Firing)]
    );
    let t = &ev.transitions[0];
    assert!(t.notify);
    assert!(t.message.contains("000_000"), "{}", t.message);
    // It holds back alarm firings: it goes out at their level (to the alarm recipients).
    assert_eq!(t.level, Level::Alarm);
    // Held back: 9 × (warning + alarm) firings + f's resolution + the control field's own
    // warning (it is over the 0.030 limit too) = 20.
    assert!(t.message.contains("20 transition(s)"), "{}", t.message);
    let deform = |s: &[AlertState]| -> Vec<AlertState> {
        s.iter()
            .filter(|x| !x.alert.starts_with("system:"))
            .cloned()
            .collect()
    };
    assert_eq!(deform(&ev.states), deform(&before));

    // Epoch 3: registration fixed: the control alert resolves and f's value counts again.
    let ev = evaluate(
        &r,
        &ev.states,
        &epoch(3, day(14), vec![control, field("f", 0.0)]),
        &[],
        day(14),
    );
    assert_eq!(
        kinds(&ev),
        [
            (Some("f"), W, TransitionKind::Resolved),
            (None, SYSTEM_CONTROL_MOVED, TransitionKind::Resolved)
        ]
    );
}

#[test]
fn a_control_field_over_a_reference_limit_counts_as_moved() {
    let mut r = rules(&[rule("change_n", Level::Warning, 0.030)]);
    r.control_fields = vec!["c".into()];
    let mut c = field("c", 0.035);
    c.vs_reference.significant = false;
    let ev = evaluate(&r, &[], &epoch(1, day(0), vec![c]), &[], day(0));
    assert_eq!(
        kinds(&ev),
        [(None, SYSTEM_CONTROL_MOVED, TransitionKind::Firing)]
    );
    assert!(ev.transitions[0].message.contains("warning:change_n"));
}

#[test]
fn overdue_is_never_resolved_by_staleness_only_by_an_accepted_epoch() {
    let mut r = rules(&[rule("change_n", Level::Warning, 0.030)]);
    r.expect_every = Some(TimeDelta::days(14));
    let last = day(0);
    let ev = tick(&r, &[], Some(last), &[], day(14));
    assert!(ev.transitions.is_empty(), "exactly 14 d is not overdue");
    let ev = tick(&r, &ev.states, Some(last), &[], day(15));
    assert_eq!(kinds(&ev), [(None, SYSTEM_OVERDUE, TransitionKind::Firing)]);
    assert!(ev.transitions[0].notify);
    // Later ticks: still overdue, no repeat (no repeat_every for system alerts), no resolution.
    let ev = tick(&r, &ev.states, Some(last), &[], day(60));
    assert!(ev.transitions.is_empty());
    assert_eq!(state(&ev, None, SYSTEM_OVERDUE).phase, Phase::Firing);
    // A failed epoch is an event and does not end it.
    let failed = EpochInput {
        epoch_id: 9,
        acquired_at: day(61),
        outcome: EpochOutcome::Quarantined {
            reason: "truncated LAS header".into(),
        },
        fields: vec![],
    };
    let ev = evaluate(&r, &ev.states, &failed, &[], day(61));
    assert_eq!(
        kinds(&ev),
        [(None, SYSTEM_EPOCH_FAILED, TransitionKind::Event)]
    );
    assert!(ev.transitions[0].message.contains("truncated LAS header"));
    assert_eq!(state(&ev, None, SYSTEM_OVERDUE).phase, Phase::Firing);
    // An accepted epoch does.
    let ev = evaluate(
        &r,
        &ev.states,
        &epoch(10, day(62), vec![field("f", 0.0)]),
        &[],
        day(62),
    );
    assert_eq!(
        kinds(&ev),
        [(None, SYSTEM_OVERDUE, TransitionKind::Resolved)]
    );
}

#[test]
fn a_firing_alert_stays_firing_while_the_structure_is_overdue() {
    let mut r = rules(&[rule("change_n", Level::Warning, 0.030)]);
    r.expect_every = Some(TimeDelta::days(14));
    let ev = evaluate(
        &r,
        &[],
        &epoch(1, day(0), vec![field("f", 0.04)]),
        &[],
        day(0),
    );
    let ev = tick(&r, &ev.states, Some(day(0)), &[], day(400));
    assert_eq!(kinds(&ev), [(None, SYSTEM_OVERDUE, TransitionKind::Firing)]);
    assert_eq!(state(&ev, Some("f"), W).phase, Phase::Firing);
}

#[test]
fn rule_validation_names_the_key() {
    let mut t = rule("trend:angle", Level::Alarm, 0.1);
    t.require_significant = true;
    let e =
        validate_rules(&[rule("change_n", Level::Warning, 0.03), t], "structure[2]").unwrap_err();
    assert_eq!(e.key, "structure[2].rule[1].require_significant");

    let mut s = rule("change_n", Level::Warning, 0.03);
    s.max_p = Some(0.05);
    assert_eq!(s.validate("r").unwrap_err().key, "r.max_p");

    let mut h = rule("offset", Level::Warning, 0.03);
    h.clear_below = Some(0.04);
    assert_eq!(h.validate("r").unwrap_err().key, "r.clear_below");

    let e = rule("speed", Level::Warning, 0.03)
        .validate("r")
        .unwrap_err();
    assert_eq!(e.key, "r.metric");
    assert!(e.reason.contains("\"speed\""));

    let mut d = rule("change_n", Level::Warning, 0.03);
    d.min_duration = Some("30 days".into());
    assert_eq!(d.validate("r").unwrap_err().key, "r.min_duration");

    let e = validate_rules(
        &[
            rule("change_n", Level::Warning, 0.03),
            rule("change_n", Level::Warning, 0.04),
        ],
        "structure[0]",
    )
    .unwrap_err();
    assert_eq!(e.key, "structure[0].rule[1].name");

    let toml_rule: RuleConfig = toml::from_str(
        "metric = \"trend:angle\"\nlevel = \"alarm\"\nabove = 0.10\nmax_p = 0.05\nmin_epochs = 6\n",
    )
    .unwrap();
    let v = toml_rule.validate("r").unwrap();
    assert_eq!(v.id, "alarm:trend:angle");
    assert_eq!(v.clear_below, 0.10);
    let unknown = toml::from_str::<RuleConfig>(
        "metric = \"angle\"\nlevel = \"alarm\"\nabove = 0.1\npersistance = 2\n",
    );
    assert!(unknown.unwrap_err().to_string().contains("persistance"));
}

#[test]
fn states_and_transitions_round_trip_through_json() {
    let mut c = rule("step:tilt_u", Level::Alarm, 0.030);
    c.persistence = Some(2);
    let r = rules(&[c]);
    let mut f = field("f", 0.0);
    f.vs_previous = Some(FieldComparison {
        tilt_u_gon: -0.05,
        ..cmp("f", 0.0, 0.0, true)
    });
    let ev = evaluate(&r, &[], &epoch(1, day(0), vec![f]), &[], day(0));
    assert_eq!(ev.transitions.len(), 1);
    let json = serde_json::to_string(&ev).unwrap();
    assert!(json.contains("\"metric\":\"step:tilt_u\""), "{json}");
    let back: Evaluation = serde_json::from_str(&json).unwrap();
    assert_eq!(back, ev);
}

#[test]
fn a_control_field_that_is_only_significant_does_not_hold_back_deformation_alerts() {
    // With no registration error configured, a stable field is "significant" at sub-mm noise in
    // most real epochs: holding every such epoch back would hide real deformation.
    let mut r = rules(&[rule("change_n", Level::Warning, 0.030)]);
    r.control_fields = vec!["000_000".into()];
    let mut control = field("000_000", 0.002);
    control.vs_reference.significant = true;
    let ev = evaluate(
        &r,
        &[],
        &epoch(1, day(0), vec![control, field("f", 0.04)]),
        &[],
        day(0),
    );
    assert_eq!(kinds(&ev), [(Some("f"), W, TransitionKind::Firing)]);
}

#[test]
fn a_firing_silenced_after_earlier_notified_episodes_is_told_when_the_silence_ends() {
    // No repeat_every: the "tell once when the silence ends" reminder is the only one.
    let r = rules(&[rule("change_n", Level::Warning, 0.030)]);
    let ev = run(
        &r,
        &[
            epoch(1, day(0), vec![field("f", 0.040)]),
            epoch(2, day(30), vec![field("f", 0.0)]),
        ],
    );
    assert_eq!(notified(&ev[0]).len(), 1);
    assert_eq!(kinds(&ev[1]), [(Some("f"), W, TransitionKind::Resolved)]);
    assert_eq!(notified(&ev[1]).len(), 1);
    let silence = Silence {
        structure: S.into(),
        field: None,
        metric: None,
        from: day(50),
        until: day(65),
        who: "eng".into(),
        reason: "spillway works".into(),
    };
    let silences = std::slice::from_ref(&silence);
    let e3 = epoch(3, day(54), vec![field("f", 0.040)]);
    let ev = evaluate(&r, &ev[1].states, &e3, silences, day(54));
    assert_eq!(kinds(&ev), [(Some("f"), W, TransitionKind::Firing)]);
    assert!(!ev.transitions[0].notify);
    assert_eq!(state(&ev, Some("f"), W).last_notified_at, None);
    let ev = tick(&r, &ev.states, Some(day(54)), silences, day(60));
    assert!(ev.transitions.is_empty());
    let ev = tick(&r, &ev.states, Some(day(54)), silences, day(66));
    assert_eq!(kinds(&ev), [(Some("f"), W, TransitionKind::Reminder)]);
    assert!(ev.transitions[0].notify);
    let ev = tick(&r, &ev.states, Some(day(54)), silences, day(67));
    assert!(ev.transitions.is_empty(), "told once only");
}

#[test]
fn an_acknowledged_pending_alert_that_is_cancelled_forgets_the_acknowledgement() {
    let mut w = rule("change_n", Level::Warning, 0.030);
    w.persistence = Some(2);
    w.repeat_every = Some("1d".into());
    let r = rules(&[w]);
    let ev = run(&r, &[epoch(1, day(0), vec![field("f", 0.040)])]);
    assert_eq!(kinds(&ev[0]), [(Some("f"), W, TransitionKind::Pending)]);
    let (acked, _) = acknowledge(state(&ev[0], Some("f"), W), ack_now()).unwrap();
    let ev = evaluate(
        &r,
        &[acked],
        &epoch(2, day(7), vec![field("f", 0.0)]),
        &[],
        day(7),
    );
    assert_eq!(kinds(&ev), [(Some("f"), W, TransitionKind::Cancelled)]);
    assert_eq!(state(&ev, Some("f"), W).acknowledged, None);

    // A later, unrelated firing of the same field and rule is reminded.
    let mut states = ev.states;
    for (i, d) in [(3, 60), (4, 67)] {
        let ev = evaluate(
            &r,
            &states,
            &epoch(i, day(d), vec![field("f", 0.040)]),
            &[],
            day(d),
        );
        states = ev.states;
    }
    assert_eq!(state_in(&states, W).phase, Phase::Firing);
    let ev = tick(&r, &states, Some(day(67)), &[], day(68));
    assert_eq!(kinds(&ev), [(Some("f"), W, TransitionKind::Reminder)]);
}

fn state_in<'a>(states: &'a [AlertState], alert: &str) -> &'a AlertState {
    states.iter().find(|s| s.alert == alert).unwrap()
}

#[test]
fn a_chi2_that_cannot_be_computed_neither_advances_nor_cancels_a_significant_rule() {
    let mut w = rule("change_n", Level::Warning, 0.030);
    w.persistence = Some(2);
    w.require_significant = true;
    let r = rules(&[w]);
    // A singular covariance: chi² NaN, and so `significant` false.
    let mut nan = field("f", 0.040);
    nan.vs_reference.chi2 = f64::NAN;
    nan.vs_reference.significant = false;
    let ev = run(
        &r,
        &[
            epoch(1, day(0), vec![field("f", 0.040)]),
            epoch(2, day(7), vec![nan]),
            epoch(3, day(14), vec![field("f", 0.040)]),
        ],
    );
    assert_eq!(kinds(&ev[0]), [(Some("f"), W, TransitionKind::Pending)]);
    assert!(ev[1].transitions.is_empty(), "{:?}", kinds(&ev[1]));
    let st = state(&ev[1], Some("f"), W);
    assert_eq!((st.phase, st.over_count), (Phase::Pending, 1));
    assert_eq!(kinds(&ev[2]), [(Some("f"), W, TransitionKind::Firing)]);
}

/// A field whose fits are both good but whose comparison failed the plausibility check, as
/// `compare_field` leaves it: numbers computed, status `error`, not significant.
fn implausible_field(id: &str, change_n_m: f64) -> FieldInput {
    let mut f = field(id, change_n_m);
    f.vs_reference.status = FieldStatus::Error;
    f.vs_reference.reason = format!("change N {change_n_m:.3} m > change_max 1.000 m");
    f.vs_reference.significant = false;
    f
}

#[test]
fn an_implausible_change_of_a_well_fitted_field_is_an_alarm_until_it_is_plausible_again() {
    let r = rules(&[
        rule("change_n", Level::Warning, 0.030),
        rule("change_n", Level::Alarm, 0.050),
    ]);
    // Epoch 1: the field collapses by 1.4 m: implausible, so no deformation alert, but the
    // data-quality alert goes out at alarm level (to the alarm recipients), beside the
    // field-unusable warning (the field was ok before).
    let ev = evaluate(
        &r,
        &[],
        &epoch(1, day(0), vec![implausible_field("f", 1.4)]),
        &[],
        day(0),
    );
    assert_eq!(
        kinds(&ev),
        [
            (Some("f"), SYSTEM_FIELD_UNUSABLE, TransitionKind::Firing),
            (Some("f"), SYSTEM_IMPLAUSIBLE_CHANGE, TransitionKind::Firing)
        ]
    );
    let t = &ev.transitions[1];
    assert_eq!(t.level, Level::Alarm);
    assert!(t.notify);
    assert!(t.message.contains("1.400"), "{}", t.message);
    assert!(t.message.contains("change_max"), "{}", t.message);
    assert_eq!(
        state(&ev, Some("f"), SYSTEM_IMPLAUSIBLE_CHANGE).level,
        Level::Alarm
    );
    // Epoch 2: still implausible: nothing new (no second email per epoch).
    let ev = evaluate(
        &r,
        &ev.states,
        &epoch(2, day(7), vec![implausible_field("f", 1.5)]),
        &[],
        day(7),
    );
    assert!(ev.transitions.is_empty(), "{:?}", kinds(&ev));
    // Epoch 3: the field has no data (the wall piece is gone): no data is no all-clear.
    let mut gone = field("f", 0.0);
    gone.vs_reference = FieldComparison::empty(
        "f".into(),
        FieldStatus::NoData,
        "current: no points".into(),
        7.07,
    );
    let ev = evaluate(&r, &ev.states, &epoch(3, day(14), vec![gone]), &[], day(14));
    assert!(ev.transitions.is_empty(), "{:?}", kinds(&ev));
    assert_eq!(
        state(&ev, Some("f"), SYSTEM_IMPLAUSIBLE_CHANGE).phase,
        Phase::Firing
    );
    // Epoch 4: a plausible comparison again (repaired, or the scan fixed): it resolves.
    let ev = evaluate(
        &r,
        &ev.states,
        &epoch(4, day(21), vec![field("f", 0.001)]),
        &[],
        day(21),
    );
    assert!(
        kinds(&ev).contains(&(
            Some("f"),
            SYSTEM_IMPLAUSIBLE_CHANGE,
            TransitionKind::Resolved
        )),
        "{:?}",
        kinds(&ev)
    );
}

#[test]
fn the_implausible_change_level_follows_the_configuration() {
    let mut r = rules(&[rule("change_n", Level::Warning, 0.030)]);
    r.implausible_level = Level::Warning;
    let ev = evaluate(
        &r,
        &[],
        &epoch(1, day(0), vec![implausible_field("f", 1.4)]),
        &[],
        day(0),
    );
    let t = ev
        .transitions
        .iter()
        .find(|t| t.alert == SYSTEM_IMPLAUSIBLE_CHANGE)
        .expect("the alert fires");
    assert_eq!(t.level, Level::Warning);
}

#[test]
fn a_field_that_could_not_be_compared_is_not_an_implausible_change() {
    // A fit failure gives status error too, but with nothing computed.
    let r = rules(&[rule("change_n", Level::Warning, 0.030)]);
    let mut f = field("f", 0.0);
    f.vs_reference = FieldComparison::empty(
        "f".into(),
        FieldStatus::Error,
        "current: degenerate fit".into(),
        7.07,
    );
    let ev = evaluate(&r, &[], &epoch(1, day(0), vec![f]), &[], day(0));
    assert!(
        ev.transitions
            .iter()
            .all(|t| t.alert != SYSTEM_IMPLAUSIBLE_CHANGE),
        "{:?}",
        kinds(&ev)
    );
}

#[test]
fn implausible_changes_are_held_back_with_the_deformation_alerts_when_control_fields_moved() {
    let mut r = rules(&[rule("change_n", Level::Warning, 0.030)]);
    r.control_fields = vec!["c".into()];
    let mut moved = field("c", 0.04);
    moved.vs_reference.significant = true;
    let ev = evaluate(
        &r,
        &[],
        &epoch(1, day(0), vec![moved, implausible_field("f", 1.4)]),
        &[],
        day(0),
    );
    let alerts: Vec<&str> = ev.transitions.iter().map(|t| t.alert.as_str()).collect();
    assert!(!alerts.contains(&SYSTEM_IMPLAUSIBLE_CHANGE), "{alerts:?}");
    let t = ev
        .transitions
        .iter()
        .find(|t| t.alert == SYSTEM_CONTROL_MOVED)
        .expect("control moved");
    // What it holds back includes an alarm, so it goes to the alarm recipients.
    assert_eq!(t.level, Level::Alarm);
}

#[test]
fn the_alerts_of_a_removed_rule_end_with_a_recorded_and_told_transition() {
    // Firing warning on f; on g a firing warning and a pending alarm (persistence 3).
    let w = rule("change_n", Level::Warning, 0.030);
    let mut a = rule("change_n", Level::Alarm, 0.050);
    a.persistence = Some(3);
    let both = rules(&[w.clone(), a]);
    let ev = run(
        &both,
        &[epoch(1, day(0), vec![field("f", 0.040), field("g", 0.060)])],
    );
    assert_eq!(state(&ev[0], Some("f"), W).phase, Phase::Firing);
    assert_eq!(state(&ev[0], Some("g"), A).phase, Phase::Pending);

    // The engineer removes the alarm rule and renames the warning: both old ids are gone. The
    // first time-driven check after the restart ends them.
    let mut renamed = w;
    renamed.name = Some("crest warning".into());
    let now = rules(&[renamed]);
    let ev = tick(
        &now,
        &ev[0].states,
        Some(day(0)),
        &[],
        day(0) + TimeDelta::hours(1),
    );
    let mut k = kinds(&ev);
    k.sort_by_key(|x| x.0);
    assert_eq!(
        k,
        [
            (Some("f"), W, TransitionKind::Retired),
            (Some("g"), A, TransitionKind::Cancelled),
            (Some("g"), W, TransitionKind::Retired)
        ]
    );
    let retired = ev
        .transitions
        .iter()
        .find(|t| t.kind == TransitionKind::Retired)
        .unwrap();
    assert!(
        retired.notify,
        "the people who were told it fires are told it ends"
    );
    assert!(retired.message.contains("no longer in the configuration"));
    assert!(retired.message.contains("0.0400"), "{}", retired.message);
    let cancelled = ev
        .transitions
        .iter()
        .find(|t| t.kind == TransitionKind::Cancelled)
        .unwrap();
    assert!(!cancelled.notify);
    assert_eq!(state(&ev, Some("f"), W).phase, Phase::Resolved);
    assert_eq!(state(&ev, Some("g"), A).phase, Phase::Resolved);
    // Nothing more of them afterwards, and the renamed rule starts on its own.
    let ev = tick(&now, &ev.states, Some(day(0)), &[], day(2));
    assert!(ev.transitions.is_empty(), "{:?}", kinds(&ev));
    let ev = evaluate(
        &now,
        &ev.states,
        &epoch(2, day(7), vec![field("f", 0.040)]),
        &[],
        day(7),
    );
    assert_eq!(
        kinds(&ev),
        [(Some("f"), "crest warning", TransitionKind::Firing)]
    );
}

#[test]
fn an_epoch_also_ends_the_alerts_of_a_removed_rule() {
    let (_, states) = firing_setup(None);
    let none = rules(&[]);
    // Even a failed epoch: the removal is a fact of the configuration, not of the data.
    let mut failed = epoch(2, day(7), vec![]);
    failed.outcome = EpochOutcome::Failed {
        reason: "truncated".into(),
    };
    let ev = evaluate(&none, &states, &failed, &[], day(7));
    assert!(
        kinds(&ev).contains(&(Some("f"), W, TransitionKind::Retired)),
        "{:?}",
        kinds(&ev)
    );
}
