//! Time as the station sees it. The controller reads time only through [`Clock`], so the simulated
//! station can run faster than real time: a [`ScaledClock`] advances `speed` simulated seconds per
//! wall second, and the simulated board (whose firmware keeps its own clock in simavr) is paced to
//! the same factor.

use std::time::{Duration, Instant};

pub trait Clock: Send + Sync {
    /// Station time since the clock started.
    fn elapsed(&self) -> Duration;
    /// Simulated seconds per wall second (1 for real hardware).
    fn speed(&self) -> f64;
    /// Wall time that corresponds to a station-time interval (for waits and timeouts).
    fn to_wall(&self, station: Duration) -> Duration {
        station.div_f64(self.speed().max(1e-6))
    }
    /// Sleeps for a station-time interval.
    fn sleep(&self, station: Duration) {
        std::thread::sleep(self.to_wall(station));
    }
}

/// Wall time.
pub struct SystemClock {
    start: Instant,
}

impl SystemClock {
    pub fn new() -> Self {
        Self { start: Instant::now() }
    }
}

impl Default for SystemClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for SystemClock {
    fn elapsed(&self) -> Duration {
        self.start.elapsed()
    }
    fn speed(&self) -> f64 {
        1.0
    }
}

/// Simulated time running `speed` times faster than wall time.
pub struct ScaledClock {
    start: Instant,
    speed: f64,
}

impl ScaledClock {
    pub fn new(speed: f64) -> Self {
        Self { start: Instant::now(), speed: if speed > 0.0 { speed } else { 1.0 } }
    }
}

impl Clock for ScaledClock {
    fn elapsed(&self) -> Duration {
        self.start.elapsed().mul_f64(self.speed)
    }
    fn speed(&self) -> f64 {
        self.speed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scaled_clock_runs_faster_and_converts_waits() {
        let c = ScaledClock::new(20.0);
        assert_eq!(c.to_wall(Duration::from_secs(2)), Duration::from_millis(100));
        std::thread::sleep(Duration::from_millis(30));
        // 30 ms of wall time is at least 600 ms of station time.
        assert!(c.elapsed() >= Duration::from_millis(600), "{:?}", c.elapsed());
        assert_eq!(SystemClock::new().speed(), 1.0);
        assert_eq!(ScaledClock::new(0.0).speed(), 1.0, "a non-positive speed means real time");
    }
}
