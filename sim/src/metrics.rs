//! OpenFly's metrics, per episode and aggregated.
//!
//! NE is the 3-D distance from the final position to the goal; SR counts NE < 20 m (a Stop
//! is not required, as in OpenFly); OSR counts any position after a step within 20 m; SPL is
//! success × l / max(p, l), with l the straight start→goal distance and p the distance flown.
//! OpenFly divides by (1e-3 + p) without the max, so its SPL can exceed 1: `spl_openfly`
//! keeps that variant for comparison with published numbers.

use dreamfly_proto::pose::distance;
use serde::{Deserialize, Serialize};

/// OpenFly's success radius in metres.
pub const SUCCESS_RADIUS: f64 = 20.0;

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    LiteStop,
    ActionStop,
    StepLimit,
    /// The edge gave up after too many plan misses (land or return to start).
    Failsafe,
    /// An operator landed the vehicle.
    Operator,
}

/// What happened in one episode: enough to compute every metric.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    pub start: [f64; 3],
    pub goal: [f64; 3],
    /// Positions after each step, in order (not including the start).
    pub positions: Vec<[f64; 3]>,
    /// Distance actually flown (blocked moves add nothing).
    pub path_length: f64,
    pub collisions: u32,
    pub end: EndReason,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    pub ne: f64,
    pub success: bool,
    pub oracle_success: bool,
    pub spl: f64,
    pub spl_openfly: f64,
    pub collisions: u32,
    pub end: EndReason,
    pub steps: usize,
}

impl Trajectory {
    pub fn metrics(&self) -> EpisodeMetrics {
        let last = self.positions.last().copied().unwrap_or(self.start);
        let ne = distance(last, self.goal);
        let success = ne < SUCCESS_RADIUS;
        let oracle_success = self.positions.iter().any(|p| distance(*p, self.goal) < SUCCESS_RADIUS);
        let l = distance(self.start, self.goal);
        let s = if success { 1.0 } else { 0.0 };
        let spl = if success { if l == 0.0 { 1.0 } else { l / self.path_length.max(l) } } else { 0.0 };
        EpisodeMetrics {
            ne,
            success,
            oracle_success,
            spl,
            spl_openfly: s * l / (1e-3 + self.path_length),
            collisions: self.collisions,
            end: self.end,
            steps: self.positions.len(),
        }
    }
}

/// Means over episodes, and counts of how they ended.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Summary {
    pub episodes: usize,
    pub sr: f64,
    pub osr: f64,
    pub spl: f64,
    pub spl_openfly: f64,
    pub ne: f64,
    /// Decisions flown per episode, on average (Table 1's "mean steps").
    #[serde(default)]
    pub mean_steps: f64,
    /// Blocked moves in all episodes; on a real drone each is a crash.
    pub collisions: u64,
    /// Share of episodes that succeed without a single collision.
    #[serde(default)]
    pub collision_free_sr: f64,
    pub ended_by_litestop: usize,
    pub ended_by_action_stop: usize,
    pub ended_by_step_limit: usize,
    pub ended_by_failsafe: usize,
}

impl Summary {
    pub fn of(episodes: &[EpisodeMetrics]) -> Summary {
        let n = episodes.len();
        if n == 0 {
            return Summary::default();
        }
        let mean = |f: &dyn Fn(&EpisodeMetrics) -> f64| episodes.iter().map(f).sum::<f64>() / n as f64;
        let count = |r: EndReason| episodes.iter().filter(|e| e.end == r).count();
        Summary {
            episodes: n,
            sr: mean(&|e| e.success as u8 as f64),
            osr: mean(&|e| e.oracle_success as u8 as f64),
            spl: mean(&|e| e.spl),
            spl_openfly: mean(&|e| e.spl_openfly),
            ne: mean(&|e| e.ne),
            mean_steps: mean(&|e| e.steps as f64),
            collisions: episodes.iter().map(|e| e.collisions as u64).sum(),
            collision_free_sr: mean(&|e| (e.success && e.collisions == 0) as u8 as f64),
            ended_by_litestop: count(EndReason::LiteStop),
            ended_by_action_stop: count(EndReason::ActionStop),
            ended_by_step_limit: count(EndReason::StepLimit),
            ended_by_failsafe: count(EndReason::Failsafe),
        }
    }

    /// Collisions per episode, on average.
    pub fn collisions_per_episode(&self) -> f64 {
        if self.episodes == 0 { 0.0 } else { self.collisions as f64 / self.episodes as f64 }
    }

    /// A one-line table row: `SR OSR SPL NE collisions ends`.
    pub fn row(&self) -> String {
        format!(
            "episodes {:>4}  SR {:.3}  OSR {:.3}  SPL {:.3}  NE {:7.2} m  collisions {:>3} ({:.2}/episode)  collision-free SR {:.3}  ended by LiteStop/Stop/limit/failsafe {}/{}/{}/{}",
            self.episodes,
            self.sr,
            self.osr,
            self.spl,
            self.ne,
            self.collisions,
            self.collisions_per_episode(),
            self.collision_free_sr,
            self.ended_by_litestop,
            self.ended_by_action_stop,
            self.ended_by_step_limit,
            self.ended_by_failsafe
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn traj(positions: Vec<[f64; 3]>, path_length: f64) -> Trajectory {
        Trajectory {
            start: [0.0; 3],
            goal: [100.0, 0.0, 0.0],
            positions,
            path_length,
            collisions: 0,
            end: EndReason::ActionStop,
        }
    }

    #[test]
    fn success_and_spl_hand_computed() {
        // Stops 15 m short after flying 120 m: success, SPL = 100 / 120.
        let m = traj(vec![[50.0, 0.0, 0.0], [85.0, 0.0, 0.0]], 120.0).metrics();
        assert_eq!(m.ne, 15.0);
        assert!(m.success && m.oracle_success);
        assert!((m.spl - 100.0 / 120.0).abs() < 1e-12);
        assert!((m.spl_openfly - 100.0 / 120.001).abs() < 1e-9);
    }

    #[test]
    fn spl_is_clamped_where_openfly_is_not() {
        // A path shorter than the straight line (the goal radius allows it): OpenFly > 1, ours 1.
        let m = traj(vec![[81.0, 0.0, 0.0]], 81.0).metrics();
        assert!(m.success);
        assert_eq!(m.spl, 1.0);
        assert!(m.spl_openfly > 1.2);
    }

    #[test]
    fn oracle_success_without_success_and_3d_distance() {
        let m = traj(vec![[95.0, 0.0, 0.0], [100.0, 0.0, 30.0]], 130.0).metrics();
        assert_eq!(m.ne, 30.0);
        assert!(!m.success && m.oracle_success);
        assert_eq!(m.spl, 0.0);
        // Exactly 20 m is not a success (strict <).
        assert!(!traj(vec![[80.0, 0.0, 0.0]], 80.0).metrics().success);
    }

    #[test]
    fn summary_means_and_counts() {
        let a = traj(vec![[85.0, 0.0, 0.0]], 100.0).metrics();
        let mut b = traj(vec![[4.0, 0.0, 0.0], [7.0, 0.0, 0.0], [10.0, 0.0, 0.0]], 10.0).metrics();
        b.end = EndReason::StepLimit;
        b.collisions = 2;
        let s = Summary::of(&[a, b]);
        assert_eq!((s.episodes, s.sr, s.osr, s.collisions), (2, 0.5, 0.5, 2));
        assert_eq!((s.ended_by_action_stop, s.ended_by_step_limit, s.ended_by_litestop), (1, 1, 0));
        assert!((s.ne - (15.0 + 90.0) / 2.0).abs() < 1e-12);
        assert_eq!(s.mean_steps, 2.0);
    }
}
