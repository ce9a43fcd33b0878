//! The UFACTORY xArm 6 with its vacuum gripper: a client of the controller's native TCP protocol
//! ([`protocol`]), with timeouts on every call and a report-stream reader. A lost connection or a
//! silent controller is an error, never a hang.

pub mod protocol;

use crate::hardware::clock::Clock;
use protocol::{reg, Report, Request, Response};
use std::io::{Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum ArmError {
    #[error("arm connection: {0}")]
    Io(#[from] std::io::Error),
    #[error("arm: no reply to register {register} within {timeout_ms} ms")]
    Timeout { register: u8, timeout_ms: u64 },
    #[error("arm protocol: {0}")]
    Protocol(String),
    #[error("arm error {code}: {text}")]
    Controller { code: u8, text: &'static str },
    #[error("arm is not ready to move (state {state}): enable it and set state 0")]
    NotReady { state: u8 },
    #[error("arm motion did not finish within {0} ms")]
    MotionTimeout(u64),
    #[error("vacuum gripper: suction not reached within {0} ms")]
    Suction(u64),
    #[error(transparent)]
    Gate(#[from] crate::hardware::gate::GateRefusal),
    #[error("no answer within {0} ms")]
    NoStopAnswer(u64),
    #[error("still moving {0} ms after the stop (two joint readings 50 ms apart differ by more than 0.01°)")]
    NotStill(u64),
}

/// The xArm 6's home pose (mm, rad), where `MOVE_HOME` takes it.
pub const HOME_POSE: [f32; 6] = [207.0, 0.0, 112.0, std::f32::consts::PI, 0.0, 0.0];

/// Default unprivileged control port of the simulated arm (a real controller listens on 502).
pub const SIM_CONTROL_PORT: u16 = 5020;
/// The rich report port the SDK and this client read.
pub const REPORT_PORT: u16 = 30002;

/// A connection to an xArm controller.
pub struct XArm {
    stream: TcpStream,
    transaction: u16,
    protocol: u16,
    buf: Vec<u8>,
    pub timeout: Duration,
    pub version: String,
    report: Arc<Mutex<Option<(Report, Instant)>>>,
    report_stop: Arc<AtomicBool>,
    endpoint: (String, u16, Option<u16>),
    /// The station's motion gate: enable, motion, manual mode and vacuum pass it.
    gate: crate::hardware::gate::MotionGate,
}

impl Drop for XArm {
    fn drop(&mut self) {
        self.report_stop.store(true, Ordering::SeqCst);
    }
}

fn connect_addr(host: &str, port: u16, timeout: Duration) -> Result<TcpStream, ArmError> {
    let addr =
        (host, port).to_socket_addrs()?.next().ok_or_else(|| ArmError::Protocol(format!("{host}: no address")))?;
    let s = TcpStream::connect_timeout(&addr, timeout)?;
    s.set_nodelay(true)?;
    Ok(s)
}

impl XArm {
    /// Connects to the control port and (when given) the report port, and reads the version.
    pub fn connect(
        host: &str,
        control_port: u16,
        report_port: Option<u16>,
        timeout: Duration,
    ) -> Result<Self, ArmError> {
        let stream = connect_addr(host, control_port, timeout)?;
        stream.set_read_timeout(Some(Duration::from_millis(20)))?;
        let report = Arc::new(Mutex::new(None));
        let report_stop = Arc::new(AtomicBool::new(false));
        if let Some(p) = report_port {
            let rs = connect_addr(host, p, timeout)?;
            rs.set_read_timeout(Some(Duration::from_millis(500)))?;
            let (r, stop) = (report.clone(), report_stop.clone());
            std::thread::Builder::new().name("xarm-report".into()).spawn(move || read_reports(rs, r, stop))?;
        }
        let mut arm = Self {
            stream,
            transaction: 0,
            protocol: 2,
            buf: Vec::new(),
            timeout,
            version: String::new(),
            report,
            report_stop,
            endpoint: (host.to_string(), control_port, report_port),
            gate: Default::default(),
        };
        arm.version = arm.read_version()?;
        // Firmware 1.8.6 and later: protocol id 3 for every later request.
        if version_at_least(&arm.version, (1, 8, 6)) {
            arm.protocol = 3;
        }
        Ok(arm)
    }

    /// Connects again to the same controller (after a dropped connection).
    pub fn reconnect(&mut self) -> Result<(), ArmError> {
        let (host, control, report) = self.endpoint.clone();
        let gate = self.gate.clone();
        *self = Self::connect(&host, control, report, self.timeout)?;
        self.gate = gate;
        Ok(())
    }

    /// Shares the station's motion gate (the arm makes a gate of its own otherwise).
    pub fn set_gate(&mut self, gate: crate::hardware::gate::MotionGate) {
        self.gate = gate;
    }

    pub fn gate(&self) -> &crate::hardware::gate::MotionGate {
        &self.gate
    }

    fn pass(&self, what: &str) -> Result<(), ArmError> {
        let (host, port, _) = &self.endpoint;
        Ok(self.gate.pass(&format!("arm {host}:{port} {what}"))?)
    }

    /// A second control connection to the same controller, without a report stream: the
    /// emergency stop's own line, so that a stop never waits behind a command in progress.
    pub fn second_connection(&self) -> Result<XArm, ArmError> {
        let (host, control, _) = &self.endpoint;
        Self::connect(host, *control, None, self.timeout)
    }

    /// Sends the emergency stop (state 4) and waits, at most `within`, until the arm is still: the
    /// controller's state says stopped (an echo of the command, not proof) *and* two joint
    /// readings at least 50 ms apart agree within 0.01°. Times are the station's (`clock`: wall
    /// time on hardware, the simulated arm's time in simulation). Returns how long that took.
    pub fn stop_now(&mut self, within: Duration, clock: &dyn Clock) -> Result<Duration, ArmError> {
        let t0 = clock.elapsed();
        let saved = self.timeout;
        self.timeout = within;
        let r = self.stop_and_wait_still(t0, t0 + within, clock);
        self.timeout = saved;
        r.map_err(|e| match e {
            ArmError::Timeout { .. } | ArmError::Io(_) => ArmError::NoStopAnswer(within.as_millis() as u64),
            e => e,
        })
    }

    fn stop_and_wait_still(
        &mut self,
        t0: Duration,
        deadline: Duration,
        clock: &dyn Clock,
    ) -> Result<Duration, ArmError> {
        const APART: Duration = Duration::from_millis(50);
        const AGREE_RAD: f32 = 0.01 * std::f32::consts::PI / 180.0;
        self.emergency_stop()?;
        let mut last: Option<([f32; 7], Duration)> = None;
        loop {
            if self.state()? >= protocol::state::STOPPED {
                let now = clock.elapsed();
                match last {
                    Some((j0, at)) if now.saturating_sub(at) >= APART => {
                        let j1 = self.joints()?;
                        let moved = j0.iter().zip(&j1).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
                        if moved <= AGREE_RAD {
                            return Ok(clock.elapsed().saturating_sub(t0));
                        }
                        last = Some((j1, clock.elapsed()));
                    }
                    Some(_) => {}
                    None => last = Some((self.joints()?, clock.elapsed())),
                }
            }
            if clock.elapsed() >= deadline {
                return Err(ArmError::NotStill(clock.elapsed().saturating_sub(t0).as_millis() as u64));
            }
            clock.sleep(Duration::from_millis(5));
        }
    }

    /// The joint angles (rad), as the controller reads them.
    pub fn joints(&mut self) -> Result<[f32; 7], ArmError> {
        let t = self.timeout;
        let r = self.call(reg::GET_JOINT_POS, vec![], t)?;
        let v = protocol::parse_f32s_le(&r.params);
        if v.len() < 6 {
            return Err(ArmError::Protocol("short joint reply".into()));
        }
        let mut j = [0.0; 7];
        for (o, x) in j.iter_mut().zip(v) {
            *o = x;
        }
        Ok(j)
    }

    pub fn report(&self) -> Option<(Report, Duration)> {
        self.report.lock().ok().and_then(|r| r.as_ref().map(|(rep, t)| (rep.clone(), t.elapsed())))
    }

    fn call(&mut self, register: u8, params: Vec<u8>, timeout: Duration) -> Result<Response, ArmError> {
        self.transaction = if self.transaction == u16::MAX { 1 } else { self.transaction + 1 };
        let req = Request { transaction: self.transaction, protocol: self.protocol, register, params };
        self.buf.clear();
        self.stream.write_all(&protocol::encode_request(&req))?;
        let deadline = Instant::now() + timeout;
        loop {
            while let Some(n) = protocol::frame_len(&self.buf).map_err(|e| ArmError::Protocol(e.to_string()))? {
                let frame: Vec<u8> = self.buf.drain(..n).collect();
                let r = protocol::decode_response(&frame).map_err(|e| ArmError::Protocol(e.to_string()))?;
                if r.register == reg::FEEDBACK || r.transaction != req.transaction {
                    continue;
                }
                if r.protocol != req.protocol {
                    return Err(ArmError::Protocol(format!("protocol id {} in reply to {}", r.protocol, req.protocol)));
                }
                if r.register != register {
                    return Err(ArmError::Protocol(format!("register {} in reply to {register}", r.register)));
                }
                return Ok(r);
            }
            if Instant::now() >= deadline {
                return Err(ArmError::Timeout { register, timeout_ms: timeout.as_millis() as u64 });
            }
            let mut chunk = [0u8; 1024];
            match self.stream.read(&mut chunk) {
                Ok(0) => {
                    return Err(ArmError::Io(std::io::Error::new(
                        std::io::ErrorKind::UnexpectedEof,
                        "the controller closed the connection",
                    )))
                }
                Ok(n) => self.buf.extend_from_slice(&chunk[..n]),
                Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
                Err(e) => return Err(e.into()),
            }
        }
    }

    /// A call whose status byte must not report an error.
    fn command(&mut self, register: u8, params: Vec<u8>) -> Result<Response, ArmError> {
        let t = self.timeout;
        let r = self.call(register, params, t)?;
        if r.status & protocol::STATUS_ERROR != 0 {
            let (code, _) = self.error_warn()?;
            return Err(ArmError::Controller { code, text: protocol::error_text(code) });
        }
        Ok(r)
    }

    fn read_version(&mut self) -> Result<String, ArmError> {
        let t = self.timeout;
        let r = self.call(reg::GET_VERSION, vec![], t)?;
        let end = r.params.iter().position(|&b| b == 0).unwrap_or(r.params.len());
        Ok(String::from_utf8_lossy(&r.params[..end]).into_owned())
    }

    /// Error and warning codes.
    pub fn error_warn(&mut self) -> Result<(u8, u8), ArmError> {
        let t = self.timeout;
        let r = self.call(reg::GET_ERROR, vec![], t)?;
        Ok((r.params.first().copied().unwrap_or(0), r.params.get(1).copied().unwrap_or(0)))
    }

    pub fn state(&mut self) -> Result<u8, ArmError> {
        let t = self.timeout;
        let r = self.call(reg::GET_STATE, vec![], t)?;
        r.params.first().copied().ok_or_else(|| ArmError::Protocol("empty state reply".into()))
    }

    pub fn clean_error(&mut self) -> Result<(), ArmError> {
        let t = self.timeout;
        self.call(reg::CLEAN_ERR, vec![], t)?;
        self.call(reg::CLEAN_WAR, vec![], t)?;
        Ok(())
    }

    /// Enable the motors, position mode, state 0: ready to move.
    pub fn enable(&mut self) -> Result<(), ArmError> {
        self.pass("enable")?;
        let t = self.timeout.max(Duration::from_secs(5));
        self.call(reg::MOTION_EN, vec![8, 1], t)?;
        self.command(reg::SET_MODE, vec![0, 0])?;
        self.command(reg::SET_STATE, vec![0])?;
        Ok(())
    }

    /// Manual mode (the controller's mode 2, "freedrive"): the arm can be moved by hand with its
    /// end's button pressed. `false`: back to position mode, ready to move.
    pub fn manual_mode(&mut self, on: bool) -> Result<(), ArmError> {
        self.pass(if on { "manual mode" } else { "position mode" })?;
        self.command(reg::SET_MODE, vec![if on { 2 } else { 0 }, 0])?;
        self.command(reg::SET_STATE, vec![0])?;
        Ok(())
    }

    pub fn disable(&mut self) -> Result<(), ArmError> {
        let t = self.timeout;
        self.call(reg::MOTION_EN, vec![8, 0], t).map(|_| ())
    }

    /// Stops at once (state 4); the arm then needs enabling again.
    pub fn emergency_stop(&mut self) -> Result<(), ArmError> {
        let t = self.timeout;
        self.call(reg::SET_STATE, vec![protocol::state::STOPPED], t).map(|_| ())
    }

    fn motion(&mut self, register: u8, params: Vec<u8>) -> Result<(), ArmError> {
        self.pass(if register == reg::MOVE_LINE { "linear move" } else { "joint move" })?;
        let r = self.command(register, params)?;
        if r.status & protocol::STATUS_NOT_READY != 0 {
            let state = self.state().unwrap_or(0);
            return Err(ArmError::NotReady { state });
        }
        Ok(())
    }

    /// Linear move to `pose` (x, y, z mm; roll, pitch, yaw rad) at `speed_mm_s`.
    pub fn move_line(&mut self, pose: [f32; 6], speed_mm_s: f32, acc_mm_s2: f32) -> Result<(), ArmError> {
        let mut p = protocol::f32s_le(&pose);
        p.extend(protocol::f32s_le(&[speed_mm_s, acc_mm_s2, 0.0, -1.0]));
        p.extend_from_slice(&[0, 0, 0]);
        self.motion(reg::MOVE_LINE, p)
    }

    /// Joint move to `joints_rad` (6 joints) at `speed_rad_s`.
    pub fn move_joint(&mut self, joints_rad: [f32; 6], speed_rad_s: f32, acc_rad_s2: f32) -> Result<(), ArmError> {
        let mut j = joints_rad.to_vec();
        j.push(0.0);
        j.extend([speed_rad_s, acc_rad_s2, 0.0]);
        self.motion(reg::MOVE_JOINT, protocol::f32s_le(&j))
    }

    /// Waits until the arm is no longer moving; an error state during the move is an error.
    pub fn wait_motion(&mut self, timeout: Duration) -> Result<(), ArmError> {
        let deadline = Instant::now() + timeout;
        let mut settled = 0;
        loop {
            let s = self.state()?;
            if s >= protocol::state::STOPPED {
                let (code, _) = self.error_warn()?;
                if code != 0 {
                    return Err(ArmError::Controller { code, text: protocol::error_text(code) });
                }
                return Err(ArmError::NotReady { state: s });
            }
            settled = if s == protocol::state::MOVING { 0 } else { settled + 1 };
            if settled >= 2 {
                return Ok(());
            }
            if Instant::now() >= deadline {
                return Err(ArmError::MotionTimeout(timeout.as_millis() as u64));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    pub fn pose(&mut self) -> Result<[f32; 6], ArmError> {
        let t = self.timeout;
        let r = self.call(reg::GET_TCP_POSE, vec![], t)?;
        let v = protocol::parse_f32s_le(&r.params);
        let mut p = [0.0; 6];
        if v.len() < 6 {
            return Err(ArmError::Protocol("short pose reply".into()));
        }
        p.copy_from_slice(&v[..6]);
        Ok(p)
    }

    fn tool_write(&mut self, word: u16) -> Result<(), ArmError> {
        let mut p = vec![protocol::TOOL_HOST];
        p.extend_from_slice(&protocol::TOOL_DIGITAL_OUT.to_be_bytes());
        p.extend(protocol::f32s_le(&[word as f32]));
        p.push(0); // immediately, not queued behind motion
        self.command(reg::TGPIO_W16B, p).map(|_| ())
    }

    fn tool_read(&mut self, address: u16) -> Result<i32, ArmError> {
        let mut p = vec![protocol::TOOL_HOST];
        p.extend_from_slice(&address.to_be_bytes());
        let r = self.command(reg::TGPIO_R16B, p)?;
        let b = r.params.get(..4).ok_or_else(|| ArmError::Protocol("short tool-IO reply".into()))?;
        Ok(i32::from_be_bytes([b[0], b[1], b[2], b[3]]))
    }

    /// Vacuum gripper (plug-in connector): on = TO0 high, TO1 low; off = TO0 low, TO1 high.
    pub fn set_vacuum(&mut self, on: bool) -> Result<(), ArmError> {
        self.pass(if on { "vacuum on" } else { "vacuum off" })?;
        self.tool_write(protocol::tool_output_word(0, on))?;
        self.tool_write(protocol::tool_output_word(1, !on))
    }

    /// The suction sensor (TI0): true when the cup holds something; false when off or empty.
    pub fn suction(&mut self) -> Result<bool, ArmError> {
        let outs = self.tool_read(protocol::TOOL_DIGITAL_OUT_READBACK)?;
        if outs & 0x01 == 0 || outs & 0x02 != 0 {
            return Ok(false);
        }
        Ok(self.tool_read(protocol::TOOL_DIGITAL_IN)? & 0x01 != 0)
    }

    /// The vacuum switch (TI0) as it reads, whatever the outputs. It measures the cup's vacuum:
    /// with the vacuum off it reads off even when a cube stayed on the cup, so what stayed is
    /// asked of [`Self::proximity`] once the cup is lifted clear.
    pub fn vacuum_switch(&mut self) -> Result<bool, ArmError> {
        Ok(self.tool_read(protocol::TOOL_DIGITAL_IN)? & 0x01 != 0)
    }

    /// The cup's proximity sensor (TI1): true when something lies under the cup, held or not
    /// (its range is a few millimetres: lifted by the approach height, it sees only what is on
    /// the cup).
    pub fn proximity(&mut self) -> Result<bool, ArmError> {
        Ok(self.tool_read(protocol::TOOL_DIGITAL_IN)? & 0x02 != 0)
    }

    /// Switches suction on and waits for the sensor.
    pub fn grip(&mut self, timeout: Duration) -> Result<(), ArmError> {
        self.set_vacuum(true)?;
        let deadline = Instant::now() + timeout;
        while !self.suction()? {
            if Instant::now() >= deadline {
                return Err(ArmError::Suction(timeout.as_millis() as u64));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        Ok(())
    }
}

fn read_reports(mut s: TcpStream, out: Arc<Mutex<Option<(Report, Instant)>>>, stop: Arc<AtomicBool>) {
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    while !stop.load(Ordering::SeqCst) {
        match s.read(&mut chunk) {
            Ok(0) => break,
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => continue,
            Err(_) => break,
        }
        while buf.len() >= 4 {
            let len = u32::from_be_bytes([buf[0], buf[1], buf[2], buf[3]]) as usize;
            if !(91..=4096).contains(&len) {
                buf.clear();
                break;
            }
            if buf.len() < len {
                break;
            }
            let frame: Vec<u8> = buf.drain(..len).collect();
            if let (Some(r), Ok(mut o)) = (protocol::decode_report(&frame), out.lock()) {
                *o = Some((r, Instant::now()));
            }
        }
    }
}

/// `v1.12.10`-style version at least `min`.
pub fn version_at_least(version: &str, min: (u32, u32, u32)) -> bool {
    let Some(v) = version.rsplit(['v', 'V']).next() else { return false };
    let mut it = v.split('.').map(|p| p.trim_matches(|c: char| !c.is_ascii_digit()).parse::<u32>().unwrap_or(0));
    let v = (it.next().unwrap_or(0), it.next().unwrap_or(0), it.next().unwrap_or(0));
    v >= min
}

#[cfg(test)]
mod tests {
    #[test]
    fn versions_compare() {
        assert!(super::version_at_least("6,6,XI1300,AC1300,v2.5.0", (1, 8, 6)));
        assert!(!super::version_at_least("v1.8.5", (1, 8, 6)));
        assert!(super::version_at_least("v1.12.10", (1, 11, 100)));
    }
}
