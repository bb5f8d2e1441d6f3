//! The flight check behind `dreamfly mavlink-preflight` and the SITL tests: take off, fly a
//! list of actions, hover, land — and measure each step from the vehicle's own reported poses
//! against the action model ([`Action::apply`] chained from the pose after take-off: the
//! route's dead reckoning).

use super::autopilot::MavlinkVehicle;
use crate::vehicle::{Vehicle, VehicleError};
use dreamfly_proto::pose::wrap_yaw;
use dreamfly_proto::{Action, Pose};
use std::time::{Duration, Instant};

/// Every kind of move and turn once, ending where it started: the preflight's default list.
pub const EVERY_KIND: [Action; 10] = [
    Action::Forward3,
    Action::TurnLeft,
    Action::Left,
    Action::Up,
    Action::Forward6,
    Action::TurnRight,
    Action::Right,
    Action::Down,
    Action::Forward9,
    Action::TurnRight,
];

/// One action as flown.
#[derive(Debug, Clone, PartialEq)]
pub struct Flown {
    /// The action.
    pub action: Action,
    /// The vehicle's reported pose when the action began.
    pub before: Pose,
    /// Where the action model says it should end (dead reckoning from the take-off pose).
    pub want: Pose,
    /// The vehicle's reported pose when the edge took the action as done.
    pub got: Pose,
    /// How long it took.
    pub seconds: f64,
}

fn metres(a: &Pose, b: &Pose) -> f64 {
    ((a.x - b.x).powi(2) + (a.y - b.y).powi(2) + (a.z - b.z).powi(2)).sqrt()
}

fn degrees(a: f64, b: f64) -> f64 {
    wrap_yaw(a - b).abs().to_degrees()
}

impl Flown {
    /// Distance between where the vehicle ended and where the action model says, metres.
    pub fn position_error_m(&self) -> f64 {
        metres(&self.got, &self.want)
    }

    /// Heading error against the action model, degrees.
    pub fn heading_error_deg(&self) -> f64 {
        degrees(self.got.yaw, self.want.yaw)
    }

    /// How far the heading moved during the action, degrees (0 is right for every move).
    pub fn heading_change_deg(&self) -> f64 {
        degrees(self.got.yaw, self.before.yaw)
    }
}

/// A hover held for a while.
#[derive(Debug, Clone, PartialEq)]
pub struct Held {
    /// How long it was watched, seconds.
    pub seconds: f64,
    /// The furthest the vehicle got from the pose the hover holds, metres.
    pub drift_m: f64,
    /// The mode it hovered in.
    pub mode: String,
}

/// What one check measured.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckReport {
    /// Arm to take-off altitude, seconds.
    pub takeoff_s: f64,
    /// Every action, in order.
    pub flown: Vec<Flown>,
    /// The hover after the last action.
    pub hover: Held,
    /// LAND to on the ground, seconds.
    pub land_s: f64,
}

impl CheckReport {
    /// Where the route ended against its dead reckoning, metres.
    pub fn route_error_m(&self) -> f64 {
        self.flown.last().map_or(0.0, Flown::position_error_m)
    }

    /// Per action kind: (action, count, mean and max position error m, mean and max heading
    /// error °, max heading change ° for moves), in first-flown order.
    pub fn by_kind(&self) -> Vec<KindStats> {
        let mut kinds: Vec<Action> = Vec::new();
        for f in &self.flown {
            if !kinds.contains(&f.action) {
                kinds.push(f.action);
            }
        }
        kinds
            .into_iter()
            .map(|a| {
                let of: Vec<&Flown> = self.flown.iter().filter(|f| f.action == a).collect();
                let n = of.len() as f64;
                let pos: Vec<f64> = of.iter().map(|f| f.position_error_m()).collect();
                let head: Vec<f64> = of.iter().map(|f| f.heading_error_deg()).collect();
                KindStats {
                    action: a,
                    count: of.len(),
                    mean_position_error_m: pos.iter().sum::<f64>() / n,
                    max_position_error_m: pos.iter().cloned().fold(0.0, f64::max),
                    mean_heading_error_deg: head.iter().sum::<f64>() / n,
                    max_heading_error_deg: head.iter().cloned().fold(0.0, f64::max),
                    max_heading_change_deg: a
                        .translates()
                        .then(|| of.iter().map(|f| f.heading_change_deg()).fold(0.0, f64::max)),
                    mean_seconds: of.iter().map(|f| f.seconds).sum::<f64>() / n,
                }
            })
            .collect()
    }

    /// The report as a Markdown table and a few lines, for people and docs.
    pub fn table(&self) -> String {
        let mut s = String::from(
            "| action | n | position error mean / max (m) | heading error mean / max (°) | heading change in a move, max (°) | time mean (s) |\n|---|---:|---:|---:|---:|---:|\n",
        );
        for k in self.by_kind() {
            let change = k.max_heading_change_deg.map_or("—".to_string(), |c| format!("{c:.2}"));
            s += &format!(
                "| {} | {} | {:.3} / {:.3} | {:.2} / {:.2} | {change} | {:.1} |\n",
                k.action,
                k.count,
                k.mean_position_error_m,
                k.max_position_error_m,
                k.mean_heading_error_deg,
                k.max_heading_error_deg,
                k.mean_seconds
            );
        }
        s += &format!(
            "\ntake-off {:.1} s; route end {:.3} m from its dead reckoning; hover ({}) drifted {:.3} m in {:.0} s; land {:.1} s\n",
            self.takeoff_s,
            self.route_error_m(),
            self.hover.mode,
            self.hover.drift_m,
            self.hover.seconds,
            self.land_s
        );
        s
    }
}

/// One action kind's numbers in a [`CheckReport`].
#[derive(Debug, Clone, PartialEq)]
pub struct KindStats {
    /// The action.
    pub action: Action,
    /// How often it was flown.
    pub count: usize,
    /// Position error against the action model, metres.
    pub mean_position_error_m: f64,
    /// The largest of them.
    pub max_position_error_m: f64,
    /// Heading error against the action model, degrees.
    pub mean_heading_error_deg: f64,
    /// The largest of them.
    pub max_heading_error_deg: f64,
    /// For moves: the largest heading change during one (turns: `None`).
    pub max_heading_change_deg: Option<f64>,
    /// Time per action, seconds.
    pub mean_seconds: f64,
}

/// Watches the vehicle hover for `seconds` (10 Hz), returning the furthest it got from the pose
/// the hover holds (the intended pose, where the actions so far put it by the action model).
pub async fn watch_hover(v: &mut MavlinkVehicle, seconds: f64) -> Result<Held, VehicleError> {
    v.hover().await?;
    let from = v.intended_pose().unwrap_or_else(|| v.pose());
    let started = Instant::now();
    let mut drift: f64 = 0.0;
    while started.elapsed().as_secs_f64() < seconds {
        tokio::time::sleep(Duration::from_millis(100)).await;
        drift = drift.max(metres(&v.pose(), &from));
    }
    Ok(Held { seconds, drift_m: drift, mode: v.mode() })
}

/// Takes off, flies `actions`, hovers for `hover_s` and lands, measuring every step;
/// `progress` hears each line as it happens.
pub async fn fly_check(
    v: &mut MavlinkVehicle,
    actions: &[Action],
    hover_s: f64,
    progress: &mut dyn FnMut(&str),
) -> Result<CheckReport, VehicleError> {
    let t = Instant::now();
    v.take_off().await?;
    let takeoff_s = t.elapsed().as_secs_f64();
    let mut want = v.intended_pose().unwrap_or_else(|| v.pose());
    progress(&format!("airborne after {takeoff_s:.1} s: mode {}, pose {}", v.mode(), show(&v.pose())));
    let mut flown = Vec::new();
    for &action in actions {
        let before = v.pose();
        want = action.apply(&want);
        let t = Instant::now();
        let done = v.execute(action).await.map_err(|e| annotate(e, &format!("{action}")))?;
        let f = Flown { action, before, want, got: done.pose, seconds: t.elapsed().as_secs_f64() };
        progress(&format!(
            "{action}: {:.1} s, at {}, {:.3} m and {:.2}° off the action model",
            f.seconds,
            show(&f.got),
            f.position_error_m(),
            f.heading_error_deg()
        ));
        flown.push(f);
    }
    let hover = watch_hover(v, hover_s).await?;
    progress(&format!("hover ({}): {:.3} m drift in {hover_s:.0} s", hover.mode, hover.drift_m));
    let t = Instant::now();
    v.land_and_wait().await?;
    let land_s = t.elapsed().as_secs_f64();
    progress(&format!("landed after {land_s:.1} s ({:?}): mode {}", v.landed_state(), v.mode()));
    Ok(CheckReport { takeoff_s, flown, hover, land_s })
}

fn show(p: &Pose) -> String {
    format!("x {:.2} y {:.2} z {:.2} yaw {:.1}°", p.x, p.y, p.z, p.yaw.to_degrees())
}

fn annotate(e: VehicleError, what: &str) -> VehicleError {
    match e {
        VehicleError::Link(m) => VehicleError::Link(format!("{what}: {m}")),
        VehicleError::Refused { what: w, why } => VehicleError::Refused { what: format!("{what}: {w}"), why },
        VehicleError::Camera(m) => VehicleError::Camera(format!("{what}: {m}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_are_summarised_from_the_flown_poses() {
        let start = Pose::new(0.0, 0.0, 10.0, 0.0);
        let want = Action::Left.apply(&start);
        let got = Pose::new(want.x + 0.1, want.y, want.z, 2f64.to_radians());
        let flown = vec![
            Flown { action: Action::Left, before: start, want, got, seconds: 3.0 },
            Flown { action: Action::Left, before: start, want, got: want, seconds: 1.0 },
        ];
        let r = CheckReport {
            takeoff_s: 9.0,
            flown,
            hover: Held { seconds: 10.0, drift_m: 0.05, mode: "GUIDED".into() },
            land_s: 20.0,
        };
        let [k] = r.by_kind().try_into().unwrap();
        assert_eq!(k.count, 2);
        assert!((k.mean_position_error_m - 0.05).abs() < 1e-9 && (k.max_position_error_m - 0.1).abs() < 1e-9);
        assert!((k.max_heading_change_deg.unwrap() - 2.0).abs() < 1e-9);
        assert!((k.mean_seconds - 2.0).abs() < 1e-9);
        assert_eq!(r.route_error_m(), 0.0, "the last action ended on its dead reckoning");
        assert!(r.table().contains("| left | 2 |"), "{}", r.table());
    }
}
