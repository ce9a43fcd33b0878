//! The world as the fake cameras see it, through their own narrow [`FakeScene`]: the frame a
//! camera position shows now, and the stage's last move.

use super::{lock, SharedWorld, World};
use crate::frame::Frame;
use crate::sim::fake_camera::{FakeScene, Motion};
use crate::sim::SimConfig;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// The radius of the platforms' path at the imaging points (mm): a half-step of 22.5° carries a
/// cube 39 mm, far beyond a camera's field.
pub const PATH_RADIUS_MM: f64 = 100.0;

/// The simulated world behind the fake cameras.
pub struct WorldScene(pub SharedWorld);

impl FakeScene for WorldScene {
    fn render(&self, camera: usize) -> Result<Frame, String> {
        World::render(&self.0, camera)
    }

    fn motion(&self) -> Motion {
        let w = lock(&self.0);
        let per_rev = 16.0 * w.steps_per_half_step.max(1) as f64;
        let travel_mm = w.moved_steps as f64 / per_rev * std::f64::consts::TAU * PATH_RADIUS_MM;
        Motion { start: w.moved_from, end: w.stopped_at, travel_px: travel_mm * 1000.0 / w.cfg.camera.um_per_px }
    }

    fn indicator(&self, from: Duration, to: Duration) -> f64 {
        lock(&self.0).indicator.lit_fraction(from, to)
    }
}

/// The board's indicator LED in the cameras' view: when it was switched (station time).
#[derive(Clone, Debug, Default)]
pub struct Indicator {
    switches: Vec<(Duration, bool)>,
}

impl Indicator {
    /// The LED went on or off at `at`.
    pub fn switch(&mut self, at: Duration, on: bool) {
        self.switches.push((at, on));
        // Only the recent past is ever asked for.
        if self.switches.len() > 256 {
            self.switches.drain(..128);
        }
    }

    /// The fraction of `from`‥`to` the LED was lit.
    pub fn lit_fraction(&self, from: Duration, to: Duration) -> f64 {
        if to <= from {
            return 0.0;
        }
        let mut lit = Duration::ZERO;
        let mut on_since: Option<Duration> = None;
        for &(at, on) in &self.switches {
            match (on, on_since) {
                (true, None) => on_since = Some(at),
                (false, Some(s)) => {
                    lit += overlap(s, at, from, to);
                    on_since = None;
                }
                _ => {}
            }
        }
        if let Some(s) = on_since {
            lit += overlap(s, to.max(s), from, to);
        }
        lit.as_secs_f64() / (to - from).as_secs_f64()
    }
}

fn overlap(a: Duration, b: Duration, from: Duration, to: Duration) -> Duration {
    b.min(to).saturating_sub(a.max(from))
}

impl WorldScene {
    /// Takes the cubes off the imaging points (`cameras check` stamps the empty views).
    pub fn empty_imaging_points(&self) {
        lock(&self.0).clear_carousel();
    }
}

/// The world of the station's configuration with a cube at each imaging point and the stage at
/// rest: what fake cameras show to `cubeqc cameras` outside a running station.
pub fn still_scene(cfg: &crate::station::StationConfig) -> Result<WorldScene, crate::station::devices::DeviceError> {
    let world_cfg = crate::config::load_or_default(&cfg.sim.world, SimConfig::load)?;
    let mut world = World::new(world_cfg, cfg.sim.seed, cfg.sim.station_seed, cfg.valve_geometry());
    for position in [crate::station::carousel::POINT1_POSITION, crate::station::carousel::POINT2_POSITION] {
        let platform = world.platform_at(position);
        world.load(platform);
    }
    Ok(WorldScene(Arc::new(Mutex::new(world))))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_lit_fraction_counts_only_the_time_inside_the_window() {
        let ms = Duration::from_millis;
        let mut i = Indicator::default();
        i.switch(ms(100), true);
        i.switch(ms(150), false);
        i.switch(ms(300), true);
        // 100‥150 lit inside 0‥200: a quarter; 140‥160: half; 250‥350: half (still lit at 350).
        assert!((i.lit_fraction(ms(0), ms(200)) - 0.25).abs() < 1e-9);
        assert!((i.lit_fraction(ms(140), ms(160)) - 0.5).abs() < 1e-9);
        assert!((i.lit_fraction(ms(250), ms(350)) - 0.5).abs() < 1e-9);
        assert_eq!(i.lit_fraction(ms(160), ms(290)), 0.0);
    }
}
