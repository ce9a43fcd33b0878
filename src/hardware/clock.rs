//! Time as the station sees it. The controller and the board link read time only through
//! [`Clock`], so the simulated station can run faster than real time. On the simulated station the
//! clock is a [`FollowedClock`]: it follows the simulated board's own clock (the firmware's time in
//! simavr, paced to `speed` × wall time), so that a starved simulator slows the whole station down
//! instead of tripping its timeouts. A [`ScaledClock`] advances `speed` simulated seconds per wall
//! second for parts without a board.

use std::sync::{Condvar, Mutex};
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

/// Station time that follows another clock's reports (the simulated board's `T <ms>` lines,
/// every `interval` of its time). Between reports it runs on at its nominal speed, but never
/// more than one interval past the last report: it cannot run ahead of a starved source.
pub struct FollowedClock {
    now: Mutex<(Duration, Instant)>,
    cv: Condvar,
    speed: f64,
    interval: Duration,
}

impl FollowedClock {
    /// `speed`: the nominal simulated seconds per wall second (for estimates only).
    pub fn new(speed: f64, interval: Duration) -> Self {
        Self {
            now: Mutex::new((Duration::ZERO, Instant::now())),
            cv: Condvar::new(),
            speed: if speed > 0.0 { speed } else { 1.0 },
            interval,
        }
    }

    /// The followed clock reads `now` (never goes back).
    pub fn advance_to(&self, now: Duration) {
        let mut g = self.now.lock().unwrap_or_else(|p| p.into_inner());
        if now > g.0 {
            *g = (now, Instant::now());
            self.cv.notify_all();
        }
    }

    fn read(&self, g: &(Duration, Instant)) -> Duration {
        g.0 + g.1.elapsed().mul_f64(self.speed).min(self.interval)
    }
}

impl Clock for FollowedClock {
    fn elapsed(&self) -> Duration {
        let g = self.now.lock().unwrap_or_else(|p| p.into_inner());
        self.read(&g)
    }
    fn speed(&self) -> f64 {
        self.speed
    }
    /// Waits until the followed clock has advanced by `station`, however long that takes.
    fn sleep(&self, station: Duration) {
        let mut g = self.now.lock().unwrap_or_else(|p| p.into_inner());
        let until = self.read(&g) + station;
        while self.read(&g) < until {
            g = self.cv.wait_timeout(g, Duration::from_millis(50)).map(|r| r.0).unwrap_or_else(|p| p.into_inner().0);
        }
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

    #[test]
    fn followed_clock_moves_only_with_its_source() {
        let c = std::sync::Arc::new(FollowedClock::new(4.0, Duration::from_millis(20)));
        std::thread::sleep(Duration::from_millis(30));
        assert_eq!(c.elapsed(), Duration::from_millis(20), "no report: one interval at most");
        c.advance_to(Duration::from_millis(300));
        c.advance_to(Duration::from_millis(200));
        let t = c.elapsed();
        assert!(t >= Duration::from_millis(300) && t <= Duration::from_millis(320), "never back: {t:?}");
        let c2 = c.clone();
        let t = std::thread::spawn(move || c2.sleep(Duration::from_millis(100)));
        std::thread::sleep(Duration::from_millis(30));
        assert!(!t.is_finished(), "a sleep waits for the source's time");
        c.advance_to(Duration::from_millis(400));
        t.join().unwrap();
    }
}
