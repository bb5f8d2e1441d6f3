//! The fleet's alert log: what an operator must notice — a hover fallback, a lost vehicle link,
//! a UAV gone silent, an envelope veto, a line from the autopilot, LiteStop ending an episode —
//! each with its time and UAV, kept until an operator acknowledges it and after (with who did),
//! so a badge that changed back while nobody looked is still on record.
//!
//! Alerts are raised on a change, not on every message that repeats it: a UAV in
//! HOVER_FALLBACK for 20 telemetry messages is one alert.

use dreamfly_proto::{FlightStatus, Telemetry};
use serde::Serialize;
use std::collections::VecDeque;

/// Alerts kept, acknowledged or not; the oldest go first.
pub const MAX_ALERTS: usize = 1000;

/// Why the envelope refused a move: telemetry whose reason starts with this is a veto
/// (the edge's `envelope::Veto` wording, docs/protocol.md).
pub const VETO_PREFIX: &str = "envelope:";

/// What happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum AlertKind {
    /// No usable plan in time: the edge hovers (HOVER_FALLBACK).
    HoverFallback,
    /// The edge lost its vehicle (LINK_LOST).
    LinkLost,
    /// Nothing from the UAV for the configured silence: the console lost it.
    Offline,
    /// The flight envelope refused a planned move (not flown).
    EnvelopeVeto,
    /// The autopilot said something (MAVLink STATUSTEXT: refusals, failsafes, EKF).
    Autopilot,
    /// LiteStop ended an episode: the UAV believes it has arrived.
    LiteStop,
}

/// How loud the console is about it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    /// Needs an operator's eyes: the UAV is not flying its mission as planned.
    Warning,
    /// Worth knowing, nothing is wrong.
    Info,
}

impl AlertKind {
    /// How loud.
    pub fn severity(self) -> Severity {
        match self {
            AlertKind::LiteStop | AlertKind::Autopilot => Severity::Info,
            _ => Severity::Warning,
        }
    }
}

/// One alert, as `GET /api/alerts` and the `alert` frame carry it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Alert {
    /// Increasing from 1 within this console process.
    pub id: u64,
    /// When the console raised it, ms since the Unix epoch.
    pub time_ms: u64,
    /// The UAV it is about.
    pub uav: String,
    /// What happened.
    pub kind: AlertKind,
    /// [`AlertKind::severity`].
    pub severity: Severity,
    /// In words: the edge's reason, the autopilot's line.
    pub message: String,
    /// The operator who acknowledged it; `None` while open.
    pub acked_by: Option<String>,
    /// When, ms since the Unix epoch.
    pub acked_ms: Option<u64>,
}

/// `POST /api/alerts/{id}/ack` for an id not (or no longer) in the log.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("no alert {0} (unknown, or among the oldest dropped after {MAX_ALERTS})")]
pub struct NoSuchAlert(pub u64);

/// The log, oldest first.
#[derive(Debug, Default)]
pub struct Alerts {
    next_id: u64,
    log: VecDeque<Alert>,
}

impl Alerts {
    /// Adds an open alert and returns it.
    pub fn raise(&mut self, uav: &str, kind: AlertKind, message: String, time_ms: u64) -> Alert {
        self.next_id += 1;
        let alert = Alert {
            id: self.next_id,
            time_ms,
            uav: uav.to_string(),
            kind,
            severity: kind.severity(),
            message,
            acked_by: None,
            acked_ms: None,
        };
        if self.log.len() == MAX_ALERTS {
            self.log.pop_front();
        }
        self.log.push_back(alert.clone());
        alert
    }

    /// Marks alert `id` acknowledged by `operator`; acknowledging it again changes nothing
    /// (the first operator stays on record). Returns the alert as it now is.
    pub fn ack(&mut self, id: u64, operator: &str, time_ms: u64) -> Result<Alert, NoSuchAlert> {
        let a = self.log.iter_mut().find(|a| a.id == id).ok_or(NoSuchAlert(id))?;
        if a.acked_by.is_none() {
            a.acked_by = Some(operator.to_string());
            a.acked_ms = Some(time_ms);
        }
        Ok(a.clone())
    }

    /// Every kept alert, oldest first.
    pub fn list(&self) -> Vec<Alert> {
        self.log.iter().cloned().collect()
    }
}

/// The alerts one telemetry message raises, given the status and reason the UAV had before
/// it (`None`: its first message).
pub fn from_telemetry(before: Option<(FlightStatus, Option<&str>)>, t: &Telemetry) -> Vec<(AlertKind, String)> {
    let (was, was_reason) = match before {
        Some((s, r)) => (Some(s), r),
        None => (None, None),
    };
    let reason = t.reason.as_deref();
    let mut raised = Vec::new();
    let entered = |s: FlightStatus| t.status == s && was != Some(s);
    let because = |what: &str| reason.map_or_else(|| what.to_string(), |r| format!("{what}: {r}"));
    if entered(FlightStatus::HoverFallback) {
        raised.push((AlertKind::HoverFallback, because("hovering, no plan in time")));
    }
    if entered(FlightStatus::LinkLost) {
        raised.push((AlertKind::LinkLost, because("vehicle link lost")));
    }
    let vetoed = |r: Option<&str>| r.is_some_and(|r| r.starts_with(VETO_PREFIX));
    // One alert per run of vetoes: the next decision may be vetoed again for the same reason.
    if vetoed(reason) && (!vetoed(was_reason) || was_reason != reason) {
        raised.push((AlertKind::EnvelopeVeto, reason.unwrap_or_default().to_string()));
    }
    raised.extend(t.notices.iter().map(|n| (AlertKind::Autopilot, n.clone())));
    raised
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::state::test_telemetry;

    fn kinds(v: &[(AlertKind, String)]) -> Vec<AlertKind> {
        v.iter().map(|(k, _)| *k).collect()
    }

    #[test]
    fn a_change_raises_one_alert_and_its_repeats_none() {
        let mut t = test_telemetry("u", 3, FlightStatus::HoverFallback);
        t.reason = Some("no plan within 500 ms".into());
        let first = from_telemetry(Some((FlightStatus::Flying, None)), &t);
        assert_eq!(first, [(AlertKind::HoverFallback, "hovering, no plan in time: no plan within 500 ms".into())]);
        assert!(from_telemetry(Some((FlightStatus::HoverFallback, t.reason.as_deref())), &t).is_empty());
        let lost = test_telemetry("u", 3, FlightStatus::LinkLost);
        assert_eq!(kinds(&from_telemetry(Some((FlightStatus::Flying, None)), &lost)), [AlertKind::LinkLost]);
        assert_eq!(kinds(&from_telemetry(None, &lost)), [AlertKind::LinkLost], "a UAV first heard lost");
    }

    #[test]
    fn vetoes_are_one_alert_per_run_and_autopilot_lines_one_each() {
        let mut t = test_telemetry("u", 3, FlightStatus::Flying);
        t.reason = Some("envelope: Forward9 needs 9.0 m free, the vehicle senses 2.0 m".into());
        t.notices = vec!["PreArm: GPS".into(), "EKF3 IMU0 is using GPS".into()];
        let raised = from_telemetry(Some((FlightStatus::Flying, None)), &t);
        assert_eq!(kinds(&raised), [AlertKind::EnvelopeVeto, AlertKind::Autopilot, AlertKind::Autopilot]);
        t.notices.clear();
        assert!(from_telemetry(Some((FlightStatus::Flying, t.reason.as_deref())), &t).is_empty());
        let other = Some("envelope: Up would end at 130.0 m, outside 5.0–120.0 m");
        assert_eq!(kinds(&from_telemetry(Some((FlightStatus::Flying, other)), &t)), [AlertKind::EnvelopeVeto]);
        t.reason = Some("hold ordered by alice".into());
        assert!(from_telemetry(Some((FlightStatus::Flying, None)), &t).is_empty());
    }

    #[test]
    fn the_log_is_bounded_and_an_ack_keeps_the_first_operator() {
        let mut log = Alerts::default();
        for i in 0..(MAX_ALERTS + 5) {
            log.raise("u", AlertKind::Offline, format!("silent {i}"), i as u64);
        }
        let all = log.list();
        assert_eq!((all.len(), all[0].id, all[all.len() - 1].id), (MAX_ALERTS, 6, MAX_ALERTS as u64 + 5));
        assert_eq!(log.ack(3, "alice", 10), Err(NoSuchAlert(3)), "dropped");
        let a = log.ack(7, "alice", 10).unwrap();
        assert_eq!((a.acked_by.as_deref(), a.acked_ms), (Some("alice"), Some(10)));
        let again = log.ack(7, "bob", 11).unwrap();
        assert_eq!((again.acked_by.as_deref(), again.acked_ms), (Some("alice"), Some(10)));
        assert_eq!(all[0].severity, Severity::Warning);
    }
}
