//! Recording a flight as it is flown: [`fly_recorded`] wraps the planner and the link so that
//! every request, answer, telemetry message, camera frame and command of the flight goes into
//! its MCAP file ([`dreamfly_proto::recording`] is the format, its writer and its readers).

pub use dreamfly_proto::recording::*;

use crate::flight::{FlightConfig, FlightError, FlightReport, Link, Mission, fly};
use crate::vehicle::Vehicle;
use dreamfly_proto::{CameraFrame, OperatorCommand, PlanError, PlanReply, PlanRequest, Planner, Telemetry};
use std::path::Path;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

/// Flies `mission` as [`fly`] does, recording it into `<dir>/<uav>-<episode>.mcap` when `dir`
/// is given. A recording that cannot be made is logged and the flight flown unrecorded: a
/// full disk must not ground a drone.
pub async fn fly_recorded<P: Planner, V: Vehicle>(
    dir: Option<&Path>,
    planner: &P,
    vehicle: &mut V,
    mission: &Mission,
    cfg: &FlightConfig,
    link: &mut dyn Link,
) -> Result<FlightReport, FlightError> {
    let Some(dir) = dir else { return fly(planner, vehicle, mission, cfg, link).await };
    let path = dir.join(format!("{}-{}.mcap", mission.uav, mission.episode));
    let recorder = match Recorder::create(&path) {
        Ok(r) => Arc::new(Mutex::new(r)),
        Err(e) => {
            tracing::error!(uav = %mission.uav, "flying unrecorded: {e}");
            return fly(planner, vehicle, mission, cfg, link).await;
        }
    };
    let report = {
        let planner = RecordedPlanner { inner: planner, rec: recorder.clone() };
        let mut link = RecordedLink { inner: link, rec: recorder.clone() };
        fly(&planner, vehicle, mission, cfg, &mut link).await
    };
    match Arc::try_unwrap(recorder).map(|m| m.into_inner().unwrap_or_else(|p| p.into_inner()).finish()) {
        Ok(Ok(path)) => tracing::info!(uav = %mission.uav, "recorded {}", path.display()),
        Ok(Err(e)) => tracing::error!(uav = %mission.uav, "recording not completed: {e}"),
        Err(_) => tracing::error!(uav = %mission.uav, "recording still in use; left unfinished"),
    }
    report
}

fn lock(rec: &Mutex<Recorder>) -> MutexGuard<'_, Recorder> {
    rec.lock().unwrap_or_else(|p| p.into_inner())
}

/// A planner whose requests and answers are recorded.
struct RecordedPlanner<'a, P> {
    inner: &'a P,
    rec: Arc<Mutex<Recorder>>,
}

impl<P: Planner> Planner for RecordedPlanner<'_, P> {
    async fn plan(&self, req: PlanRequest) -> Result<PlanReply, PlanError> {
        lock(&self.rec).request(&req);
        let (step, asked) = (req.step, Instant::now());
        let answer = self.inner.plan(req).await;
        lock(&self.rec).answer(step, &answer, asked.elapsed().as_secs_f64() * 1e3);
        answer
    }
}

/// A link whose telemetry, camera frames (every one, before the link thins them) and commands
/// are recorded.
struct RecordedLink<'a> {
    inner: &'a mut dyn Link,
    rec: Arc<Mutex<Recorder>>,
}

impl Link for RecordedLink<'_> {
    fn telemetry(&mut self, t: Telemetry) {
        lock(&self.rec).telemetry(&t);
        self.inner.telemetry(t);
    }

    fn camera(&mut self, frame: CameraFrame) {
        lock(&self.rec).camera(&frame);
        self.inner.camera(frame);
    }

    fn command(&mut self) -> Option<OperatorCommand> {
        let c = self.inner.command()?;
        lock(&self.rec).command(&c);
        Some(c)
    }
}
