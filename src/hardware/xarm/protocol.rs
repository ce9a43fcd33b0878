//! The xArm controller's private TCP protocol (port 502): framing, registers, status bits, error
//! codes and the report frame. Pure functions, shared by the client and the simulated arm.
//!
//! Request: `u16 transaction, u16 protocol, u16 length (= 1 + params), u8 register, params`.
//! Reply: the same transaction and protocol, `length = 2 + params`, the register, a status byte,
//! params. Header fields are big-endian; f32 parameters little-endian.

use thiserror::Error;

pub mod reg {
    pub const GET_VERSION: u8 = 1;
    pub const MOTION_EN: u8 = 11;
    pub const SET_STATE: u8 = 12;
    pub const GET_STATE: u8 = 13;
    pub const GET_CMDNUM: u8 = 14;
    pub const GET_ERROR: u8 = 15;
    pub const CLEAN_ERR: u8 = 16;
    pub const CLEAN_WAR: u8 = 17;
    pub const SET_MODE: u8 = 19;
    pub const MOVE_LINE: u8 = 21;
    pub const MOVE_JOINT: u8 = 23;
    pub const MOVE_HOME: u8 = 25;
    pub const GET_TCP_POSE: u8 = 41;
    pub const GET_JOINT_POS: u8 = 42;
    pub const TGPIO_W16B: u8 = 127;
    pub const TGPIO_R16B: u8 = 128;
    pub const SET_FEEDBACK_TYPE: u8 = 254;
    pub const FEEDBACK: u8 = 0xFF;
}

/// Tool-IO addresses (registers 127/128).
pub const TOOL_DIGITAL_IN: u16 = 0x0A14;
pub const TOOL_DIGITAL_OUT: u16 = 0x0A15;
pub const TOOL_DIGITAL_OUT_READBACK: u16 = 0x0A18;
/// Host id of the tool IO.
pub const TOOL_HOST: u8 = 9;

/// Status byte bits.
pub const STATUS_NOT_READY: u8 = 0x10;
pub const STATUS_WARNING: u8 = 0x20;
pub const STATUS_ERROR: u8 = 0x40;

/// Arm states (GET_STATE, report byte 4 low nibble).
pub mod state {
    pub const MOVING: u8 = 1;
    pub const READY: u8 = 2;
    pub const PAUSED: u8 = 3;
    pub const STOPPED: u8 = 4;
    pub const CONFIG_CHANGED: u8 = 5;
}

#[derive(Debug, Error, Clone, PartialEq)]
pub enum FrameError {
    #[error("frame too short ({0} bytes)")]
    Short(usize),
    #[error("frame length field {0} is impossible")]
    Length(usize),
}

#[derive(Clone, Debug, PartialEq)]
pub struct Request {
    pub transaction: u16,
    pub protocol: u16,
    pub register: u8,
    pub params: Vec<u8>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Response {
    pub transaction: u16,
    pub protocol: u16,
    pub register: u8,
    pub status: u8,
    pub params: Vec<u8>,
}

pub fn encode_request(r: &Request) -> Vec<u8> {
    let mut v = Vec::with_capacity(7 + r.params.len());
    v.extend_from_slice(&r.transaction.to_be_bytes());
    v.extend_from_slice(&r.protocol.to_be_bytes());
    v.extend_from_slice(&((1 + r.params.len()) as u16).to_be_bytes());
    v.push(r.register);
    v.extend_from_slice(&r.params);
    v
}

pub fn encode_response(r: &Response) -> Vec<u8> {
    let mut v = Vec::with_capacity(8 + r.params.len());
    v.extend_from_slice(&r.transaction.to_be_bytes());
    v.extend_from_slice(&r.protocol.to_be_bytes());
    v.extend_from_slice(&((2 + r.params.len()) as u16).to_be_bytes());
    v.push(r.register);
    v.push(r.status);
    v.extend_from_slice(&r.params);
    v
}

/// Length of the first whole frame in `buf` (header included), None when more bytes are needed.
pub fn frame_len(buf: &[u8]) -> Result<Option<usize>, FrameError> {
    if buf.len() < 6 {
        return Ok(None);
    }
    let len = u16::from_be_bytes([buf[4], buf[5]]) as usize;
    if len == 0 {
        return Err(FrameError::Length(len));
    }
    Ok((buf.len() >= 6 + len).then_some(6 + len))
}

/// Decodes one whole request frame (see [`frame_len`]).
pub fn decode_request(frame: &[u8]) -> Result<Request, FrameError> {
    if frame.len() < 7 {
        return Err(FrameError::Short(frame.len()));
    }
    Ok(Request {
        transaction: u16::from_be_bytes([frame[0], frame[1]]),
        protocol: u16::from_be_bytes([frame[2], frame[3]]),
        register: frame[6],
        params: frame[7..].to_vec(),
    })
}

/// Decodes one whole reply frame.
pub fn decode_response(frame: &[u8]) -> Result<Response, FrameError> {
    if frame.len() < 8 {
        return Err(FrameError::Short(frame.len()));
    }
    Ok(Response {
        transaction: u16::from_be_bytes([frame[0], frame[1]]),
        protocol: u16::from_be_bytes([frame[2], frame[3]]),
        register: frame[6],
        status: frame[7],
        params: frame[8..].to_vec(),
    })
}

pub fn f32s_le(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

pub fn parse_f32s_le(bytes: &[u8]) -> Vec<f32> {
    bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

/// The controller's error codes.
pub fn error_text(code: u8) -> &'static str {
    match code {
        0 => "no error",
        1 => "emergency-stop button on the controller pressed",
        2 => "control-box emergency IO triggered",
        3 => "three-state-switch emergency stop pressed",
        10 => "servo motor error",
        11..=17 => "servo motor error on a joint",
        18 => "force-torque sensor communication error",
        19 => "end-effector communication error",
        21 => "kinematic error",
        22 => "self-collision",
        23 => "joint angle exceeds its limit",
        24 => "speed exceeds its limit",
        25 => "planning error",
        26 => "Linux RT error",
        27 => "command reply error",
        28 => "end-module communication error",
        30 => "feedback speed exceeds its limit",
        31 => "collision caused abnormal current",
        32 => "three-point circle calculation error",
        33 => "controller GPIO error",
        34 => "recording timeout",
        35 => "safety boundary limit",
        36 => "too many delayed IO commands",
        37 => "abnormal movement in manual mode",
        38 => "abnormal joint angle",
        39 => "power-board communication error",
        40 => "no inverse-kinematics solution",
        41 | 42 => "friction or calibration file invalid",
        50..=53 => "force-torque sensor error",
        60 => "linear speed limit exceeded in servo mode",
        110 => "arm base board communication error",
        111 => "control-box RS-485 device error",
        _ => "other error",
    }
}

pub fn warning_text(code: u8) -> &'static str {
    match code {
        0 => "no warning",
        11 => "command buffer full",
        12 => "command parameter error",
        13 => "command (register) does not exist",
        14 => "no solution for the command",
        15 => "Modbus command queue full",
        _ => "other warning",
    }
}

/// Size of the rich report frame (port 30002) this product writes and expects at least.
pub const RICH_REPORT_LEN: usize = 587;

/// The fields of a report frame this product uses.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Report {
    pub state: u8,
    pub mode: u8,
    pub cmdnum: u16,
    pub joints_rad: [f32; 7],
    /// x, y, z (mm), roll, pitch, yaw (rad).
    pub pose: [f32; 6],
    pub motors_enabled: u8,
    pub error: u8,
    pub warn: u8,
}

/// A rich report frame (587 bytes) carrying `r`; other fields plausible (sensitivities 3, not a
/// simulation robot, firmware text).
pub fn encode_report(r: &Report) -> Vec<u8> {
    let mut v = vec![0u8; RICH_REPORT_LEN];
    v[0..4].copy_from_slice(&(RICH_REPORT_LEN as u32).to_be_bytes());
    v[4] = (r.state & 0x0F) | (r.mode << 4);
    v[5..7].copy_from_slice(&r.cmdnum.to_be_bytes());
    v[7..35].copy_from_slice(&f32s_le(&r.joints_rad));
    v[35..59].copy_from_slice(&f32s_le(&r.pose));
    v[87] = r.motors_enabled;
    v[88] = r.motors_enabled;
    v[89] = r.error;
    v[90] = r.warn;
    v[131] = 3;
    v[132] = 3;
    v[133..145].copy_from_slice(&f32s_le(&[0.0, 0.0, -1.0]));
    v[145..151].copy_from_slice(&[6, 6, 1, 1, 0, 0]);
    let fw = b"v2.5.0";
    v[151..151 + fw.len()].copy_from_slice(fw);
    v[314] = 0;
    v
}

/// Decodes a report frame of at least 91 bytes.
pub fn decode_report(frame: &[u8]) -> Option<Report> {
    if frame.len() < 91 {
        return None;
    }
    let f = |a: usize, n: usize| parse_f32s_le(&frame[a..a + 4 * n]);
    let mut joints_rad = [0.0; 7];
    joints_rad.copy_from_slice(&f(7, 7));
    let mut pose = [0.0; 6];
    pose.copy_from_slice(&f(35, 6));
    Some(Report {
        state: frame[4] & 0x0F,
        mode: frame[4] >> 4,
        cmdnum: u16::from_be_bytes([frame[5], frame[6]]),
        joints_rad,
        pose,
        motors_enabled: frame[88],
        error: frame[89],
        warn: frame[90],
    })
}

/// The tool-IO output word for setting output `n` (0‥4) to `level`, as the controller expects it.
pub fn tool_output_word(n: u8, level: bool) -> u16 {
    let bit = match n {
        0 => 0x01,
        1 => 0x02,
        2 => 0x10,
        3 => 0x04,
        _ => 0x08,
    };
    (bit << 8) | if level { bit } else { 0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_match_the_reference_examples() {
        // GET_STATE: request 00 01 00 02 00 01 0D; reply 00 01 00 02 00 03 0D 00 02.
        let req = Request { transaction: 1, protocol: 2, register: reg::GET_STATE, params: vec![] };
        assert_eq!(encode_request(&req), [0x00, 0x01, 0x00, 0x02, 0x00, 0x01, 0x0D]);
        let reply = [0x00, 0x01, 0x00, 0x02, 0x00, 0x03, 0x0D, 0x00, 0x02];
        assert_eq!(frame_len(&reply).unwrap(), Some(9));
        assert_eq!(frame_len(&reply[..8]).unwrap(), None);
        let r = decode_response(&reply).unwrap();
        assert_eq!((r.transaction, r.protocol, r.register, r.status, r.params.clone()), (1, 2, 13, 0, vec![2]));
        assert_eq!(encode_response(&r), reply);
        assert_eq!(decode_request(&encode_request(&req)).unwrap(), req);
        // Vacuum on, first write: TO0 := 1 is the word 257 sent as f32 LE 00 80 80 43.
        assert_eq!(tool_output_word(0, true), 257);
        assert_eq!(f32s_le(&[257.0]), [0x00, 0x80, 0x80, 0x43]);
        assert_eq!(
            (tool_output_word(1, false), tool_output_word(0, false), tool_output_word(1, true)),
            (512, 256, 514)
        );
    }

    #[test]
    fn report_round_trips() {
        let r = Report {
            state: 1,
            mode: 0,
            cmdnum: 1,
            joints_rad: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.0],
            pose: [200.0, 0.0, 150.0, 3.0, 0.0, 0.0],
            motors_enabled: 0x3F,
            error: 31,
            warn: 0,
        };
        let f = encode_report(&r);
        assert_eq!(f.len(), RICH_REPORT_LEN);
        assert_eq!(u32::from_be_bytes([f[0], f[1], f[2], f[3]]) as usize, f.len());
        assert_eq!(decode_report(&f).unwrap(), r);
        assert_eq!(error_text(31), "collision caused abnormal current");
        assert_eq!(error_text(23), "joint angle exceeds its limit");
    }
}
