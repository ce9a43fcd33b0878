//! Capture and measurement: both imaging points at once, the cube at point 2 classified and its
//! destination planned before the turn, point 1 analysed while the stage turns.

use super::*;

/// The cube at point 2 once classified: what the turn and the drop need.
pub(super) struct Point2 {
    pub(super) archive: Option<Archive>,
    /// Robot mode: the cube the arm is to pick and its slot.
    pub(super) pick: Option<(i64, String, u8)>,
}

/// Analyses one frame and applies the calibration of its configuration.
pub fn analyse_frame(
    frame: &Frame,
    camera: usize,
    platform: usize,
    cfg: &AnalysisConfig,
    calibration: Option<&Calibration>,
) -> FaceResult {
    let face = station_face(camera);
    match analyze_face(frame, cfg) {
        Ok(mut m) => {
            let (result, raw_mm, status) = match calibration {
                None => (Ok(m), None, "ok".to_string()),
                Some(cal) => {
                    let placement =
                        Placement { camera: Some(camera), platform: Some(platform), orientation: Some(m.orientation) };
                    match apply_calibration(&mut m, placement, cal) {
                        Ok(raw) => (Ok(m), Some(raw), "ok".to_string()),
                        Err(e) => (Err(e), None, "not_calibrated".to_string()),
                    }
                }
            };
            FaceResult { face, camera, platform, result, raw_mm, status, truth_mm: None, frame: None }
        }
        Err(e) => FaceResult {
            face,
            camera,
            platform,
            result: Err(e.to_string()),
            raw_mm: None,
            status: e.kind().into(),
            truth_mm: None,
            frame: None,
        },
    }
}

/// What a face's light is judged by: the clipped-pixel limit, and per camera the platform and
/// face grey levels stored with the calibration with the band allowed around them.
#[derive(Clone, Copy, Debug, Default)]
pub struct LightLimits {
    pub max_clipped: f64,
    pub band: f64,
    /// By camera (index 1‥6): `[platform, face]` grey at calibration.
    pub reference: [Option<[f64; 2]>; 7],
}

/// Attaches a face's frame information. A face whose frame is clipped beyond the limit, or whose
/// platform or face grey left the band around the calibration's levels, is not measured: its cube
/// goes to reinspection with the reason, never measured silently.
pub fn flag_light(r: &mut FaceResult, info: Option<crate::hardware::FrameInfo>, light: &LightLimits) {
    r.frame = info;
    let why = match (&r.result, info) {
        (Ok(_), Some(i)) if i.clipped_fraction > light.max_clipped => Some(format!(
            "clipped: {:.1} % of the frame at full scale (limit {:.1} %): light or exposure",
            i.clipped_fraction * 100.0,
            light.max_clipped * 100.0
        )),
        (Ok(m), _) => light.reference[r.camera.min(6)].and_then(|[p0, f0]| {
            let [p, f, _] = m.quality.levels;
            ((p - p0).abs() > light.band || (f - f0).abs() > light.band).then(|| {
                format!(
                    "light: platform grey {p:.0}, face grey {f:.0}; at calibration {p0:.0} and {f0:.0} (band ±{:.0})",
                    light.band
                )
            })
        }),
        _ => None,
    };
    if let Some(why) = why {
        r.status = if why.starts_with("clipped") { "clipped" } else { "light" }.into();
        r.result = Err(why);
        r.raw_mm = None;
    }
}

/// Longer side of the previews sent with captured frames.
pub const PREVIEW_SIDE_PX: usize = 480;

/// One camera's capture: the frame and its preview, or the error.
pub(super) type Shot =
    (usize, Result<(Frame, crate::frame::Preview, crate::hardware::FrameInfo), crate::hardware::CameraError>);

/// The frames of one capture, by camera.
pub(super) type Frames = Vec<(usize, Arc<Frame>)>;

/// A cube's frames to save: its database id, label and frames by camera.
pub(super) type Archive = (i64, String, Vec<(usize, Arc<Frame>)>);

/// The database rows of a cube's analysed faces.
pub(super) fn face_rows<'a>(faces: impl Iterator<Item = &'a FaceResult>) -> Vec<FaceRow> {
    faces
        .map(|f| {
            let m = f.result.as_ref().ok();
            FaceRow {
                face: f.face,
                camera: f.camera,
                platform: f.platform,
                orientation: m.map(|m| m.orientation),
                status: f.status.clone(),
                reason: f.result.as_ref().err().cloned().unwrap_or_default(),
                values_mm: m.map(|m| [m.x_hole_mm, m.y_hole_mm, m.size_x_mm, m.size_y_mm]),
                raw_mm: f.raw_mm,
                p_bump: m.map(|m| m.p_bump),
                hole_d_mm: m.map(|m| m.hole_d_mm),
                tilt_rad: m.map(|m| m.tilt_rad),
                image: None,
                frame_sequence: f.frame.and_then(|i| i.sequence),
                exposed_after_ready_ms: f.frame.and_then(|i| i.exposed_after_ready_ms),
                stale_discarded: f.frame.map(|i| i.stale_discarded),
                edge_sigma_px: m.map(|m| m.quality.blur_sigma_px),
            }
        })
        .collect()
}

impl Controller {
    /// Looks for every gone camera at its by-path link: one that is back is opened again and
    /// proven (identity, mode, controls, stream; its level on its next capture), and said so.
    pub(super) fn watch_cameras(&mut self) {
        let gone: Vec<usize> = self.cameras.gone.iter().copied().collect();
        for camera in gone {
            let Some(cam) = self.dev.cameras.get_mut(camera - 1) else { continue };
            match cam.reconnect() {
                Ok(Some(line)) => {
                    self.cameras.gone.remove(&camera);
                    self.log("camera", &line);
                    self.status();
                }
                Ok(None) => {}
                Err(e) => {
                    // Back, but not the camera it was: it stays out, and says why once.
                    self.cameras.gone.remove(&camera);
                    self.log("camera", &format!("{e}: acknowledge once it is put right"));
                }
            }
        }
    }

    /// Step 2: both imaging points at once (only the cameras whose point has a cube).
    pub(super) fn capture(&mut self) -> Step<(Frames, Truths)> {
        // A platform the loading arm dropped a cube over is imaged at point 1 though the model
        // holds nothing there: the image says whether it is empty.
        let suspect = Some(self.carousel.platform_at(POINT1_POSITION))
            .filter(|p| self.carousel.at(POINT1_POSITION).is_none() && self.load.suspect.contains_key(p));
        let p1 = self.carousel.at(POINT1_POSITION).is_some() || suspect.is_some();
        let p2 = self.carousel.at(POINT2_POSITION).is_some();
        let mut frames: Vec<(usize, Arc<Frame>)> = Vec::new();
        if p1 || p2 {
            let want = |camera: usize| if camera <= 3 { p1 } else { p2 };
            let ready_at = self.cameras.ready_at;
            let shots: Vec<Shot> = std::thread::scope(|s| {
                let handles: Vec<_> = self
                    .dev
                    .cameras
                    .iter_mut()
                    .enumerate()
                    .filter(|(i, _)| want(i + 1))
                    .map(|(i, cam)| {
                        (
                            i + 1,
                            s.spawn(move || {
                                cam.capture(ready_at).map(|shot| {
                                    let p = shot.frame.preview(PREVIEW_SIDE_PX);
                                    (shot.frame, p, shot.info)
                                })
                            }),
                        )
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|(c, h)| {
                        let r = h.join().unwrap_or_else(|_| {
                            Err(crate::hardware::CameraError::Failed {
                                camera: c,
                                source_name: String::new(),
                                message: "capture thread panicked".into(),
                            })
                        });
                        (c, r)
                    })
                    .collect()
            });
            let mut previews = Vec::new();
            for (camera, r) in shots {
                match r {
                    Ok((f, p, info)) => {
                        frames.push((camera, Arc::new(f)));
                        previews.push((camera, Arc::new(p)));
                        self.cameras.infos[camera.min(6)] = Some(info);
                    }
                    Err(e) => {
                        let kind = match e {
                            crate::hardware::CameraError::Black { .. } => FaultKind::BlackFrame,
                            crate::hardware::CameraError::Settings { .. } => FaultKind::CameraSettings,
                            crate::hardware::CameraError::Gone { camera, .. } => {
                                // Watched for at its by-path link from now on (`watch_cameras`).
                                self.cameras.gone.insert(camera);
                                FaultKind::Camera
                            }
                            _ => FaultKind::Camera,
                        };
                        return Err(self.stop(kind, &e.to_string(), true));
                    }
                }
            }
            self.send(Event::FramesCaptured { cycle: self.cycle + 1, frames: frames.clone(), previews });
        }
        if let Some(platform) = suspect {
            self.judge_suspect(platform, &frames)?;
        }
        let truths = self.dev.sim.as_ref().map(|s| s.last_truths()).unwrap_or([None; 7]);
        Ok((frames, truths))
    }

    /// A platform the loading arm dropped a cube over, at imaging point 1: loaded again when no
    /// camera there sees a cube on it, else a fault until a person has taken it off.
    fn judge_suspect(&mut self, platform: usize, frames: &Frames) -> Step<()> {
        use crate::hardware::camera::still;
        let seen: Vec<usize> = frames
            .iter()
            .filter(|(camera, f)| {
                let a = &self.analysis[(*camera).min(6)];
                *camera <= 3 && still::holds_cube(&still::look(f), a.nominal_size_mm / a.mm_per_px())
            })
            .map(|(camera, _)| *camera)
            .collect();
        let what = self.load.suspect.get(&platform).cloned().unwrap_or_default();
        if seen.is_empty() {
            self.load.suspect.remove(&platform);
            self.log("input", &format!("platform {platform} is empty at imaging point 1: it is loaded again"));
            return Ok(());
        }
        self.load.stray_seen.insert(platform);
        let cameras: Vec<String> = seen.iter().map(|c| c.to_string()).collect();
        let text = format!(
            "platform {platform} at imaging point 1 holds a cube the station did not load (cameras {} see it): \
             {what}, dropped by the loading arm, lies there: take it off, then acknowledge",
            cameras.join(", ")
        );
        Err(self.stop(FaultKind::Loader, &text, true))
    }

    /// Step 3: the cube at point 2 — analyse its three faces, classify it with its point-1 faces,
    /// plan its destination, commit, set the valve. Only this stands between capture and motion.
    pub(super) fn classify_point2(&mut self, frames: &[(usize, Arc<Frame>)], truths: &Truths) -> Step<Point2> {
        let Some(occ) = self.carousel.at(POINT2_POSITION).cloned() else {
            return Ok(Point2 { archive: None, pick: None });
        };
        let platform = occ.cube.platform;
        let (infos, light) = (self.cameras.infos, self.light_limits());
        let p2_faces: Vec<FaceResult> = frames
            .par_iter()
            .filter(|(c, _)| *c >= 4)
            .map(|(c, f)| {
                let mut r = analyse_frame(f, *c, platform, &self.analysis[(*c).min(6)], self.calibration.as_ref());
                r.truth_mm = truths[*c];
                flag_light(&mut r, infos[(*c).min(6)], &light);
                r
            })
            .collect();
        for f in &p2_faces {
            self.send(Event::FaceAnalysed {
                cycle: self.cycle + 1,
                label: occ.cube.label.clone(),
                face: Box::new(f.clone()),
            });
        }
        if occ.cube.reference {
            return self.check_reference(&occ, &p2_faces);
        }
        let no_roll = did_not_roll(&occ.point1, &p2_faces, self.cfg.analysis.same_face_um / 1000.0);
        let faces: Vec<&FaceResult> =
            if no_roll { occ.point1.iter().collect() } else { occ.point1.iter().chain(p2_faces.iter()).collect() };
        let records: Vec<FaceRecord> = faces
            .iter()
            .map(|f| FaceRecord { face: f.face, camera: Some(f.camera), result: f.result.clone() })
            .collect();
        let mut result = classify(&occ.cube.label, &records, &self.criteria, occ.cube.remeasures.is_some());
        if no_roll {
            result.reasons.retain(|r| r.key != "missing_face");
            result.reasons.push(Reason {
                verdict: Verdict::Reinspect,
                key: "no_roll".into(),
                text: "did not roll between the imaging points: point 2 saw faces 1–3 again".into(),
            });
            result.verdict = result.verdict.max(Verdict::Reinspect);
            result.category = None;
        }
        let verdict = result.verdict;
        let robot_mode = self.dev.arm.is_some();
        let (mut destination, mut detour) = plan_destination(verdict, result.category, no_roll, robot_mode);
        if let Destination::Slot(c) = destination {
            match self.db.slot_blocked(c) {
                Ok(Some(_)) => {
                    (destination, detour) = (Destination::Box(Verdict::Reinspect), Some(Detour::SlotBlocked))
                }
                Ok(None) => {}
                Err(e) => return Err(self.db_stop(e, true)),
            }
        }
        if let Destination::Slot(c) = destination {
            let n = match self.db.slot_count(c) {
                Ok(n) => n,
                Err(e) => return Err(self.db_stop(e, true)),
            };
            if n >= self.cfg.robot.slot_capacity {
                if self.sorting.box_full_for != Some(occ.cube.db_id) {
                    self.sorting.box_full_for = Some(occ.cube.db_id);
                    let text = format!(
                        "slot {c} holds {n} cubes and is full: put in an empty sorting box (Replace box), then acknowledge"
                    );
                    return Err(self.stop(FaultKind::BoxFull, &text, true));
                }
                // Acknowledged without a new box: this cube is not picked.
                (destination, detour) = (Destination::Box(Verdict::Defective), Some(Detour::SlotFull));
            }
        }
        self.sorting.box_full_for = None;
        let pick = destination.slot_number().map(|c| (occ.cube.db_id, occ.cube.label.clone(), c));
        let keep_images = verdict != Verdict::Acceptable || self.cfg.storage.save_all_images;
        let all_frames: Vec<(usize, Arc<Frame>)> =
            occ.frames.iter().cloned().chain(frames.iter().filter(|(c, _)| *c >= 4).cloned()).collect();
        let rows = face_rows(occ.point1.iter().chain(p2_faces.iter()));
        let reasons: Vec<String> = result.reasons.iter().map(|r| r.text.clone()).collect();
        let cls = Classification {
            verdict,
            reasons: reasons.join("; "),
            category: result.category,
            z_face: result.z_face,
            no_roll,
            destination,
            detour,
            remeasures: occ.cube.remeasures,
            criteria: self.criteria_id.fingerprint.clone(),
        };
        if let Err(e) = self.db.commit_classification(occ.cube.db_id, &rows, &cls) {
            return Err(self.db_stop(e, true));
        }
        if let Some(o) = self.carousel.at_mut(POINT2_POSITION) {
            o.planned = Some(destination);
        }
        self.send(Event::CubeClassified {
            label: occ.cube.label.clone(),
            result: Box::new(result),
            no_roll,
            destination,
            detour,
            truth: occ.cube.truth,
        });
        // Robot mode: the valve catches what the arm does not take, in the defective box.
        let valve_deg = match destination {
            Destination::Box(v) => self.cfg.valve_deg(v),
            Destination::Slot(_) => self.cfg.valve_deg(Verdict::Defective),
        };
        if let Err(e) = self.dev.board.set_servo(valve_deg) {
            return Err(self.stop(FaultKind::Board, &e.to_string(), true));
        }
        let archive = keep_images.then(|| (occ.cube.db_id, occ.cube.label.clone(), all_frames));
        Ok(Point2 { archive, pick })
    }

    /// Step 4: turn the stage (robot mode: half way, to the pick position); meanwhile analyse
    /// point 1 and archive images. Returns the move's result.
    pub(super) fn turn_and_analyse_point1(
        &mut self,
        op: u8,
        frames: &[(usize, Arc<Frame>)],
        truths: &Truths,
        archive: Option<Archive>,
    ) -> Result<crate::hardware::MoveDone, crate::hardware::BoardError> {
        let timeout_ms = self.cfg.board.move_timeout_ms;
        let p1 = self.carousel.at(POINT1_POSITION).map(|o| o.cube.platform);
        let p1_platform = p1.unwrap_or(0);
        let (infos, light) = (self.cameras.infos, self.light_limits());
        let (board, analysis, calibration) = (&mut self.dev.board, &self.analysis, self.calibration.as_ref());
        let images_root = self.cfg.storage.images.join(format!("run-{}", self.run));
        // Robot mode: the sorting arm waits over the pick while the stage turns there.
        let hover = (op == self.cfg.board.half_step_op).then_some(()).and(self.dev.arm.as_mut());
        let robot = &self.cfg.robot;
        self.events.send(Event::StageTurning { cycle: self.cycle + 1 });
        let t0 = Instant::now();
        let (moved, turned, p1_faces, saved, hovered) = std::thread::scope(|s| {
            let mover = s.spawn(move || timed_move(board.as_mut(), op, timeout_ms, t0));
            let hoverer = hover.map(|arm| {
                s.spawn(move || {
                    let r = crate::station::robot::to_hover(arm, robot);
                    (r, t0.elapsed())
                })
            });
            let p1_faces: Vec<FaceResult> = frames
                .par_iter()
                .filter(|(c, _)| *c <= 3 && p1.is_some())
                .map(|(c, f)| {
                    let mut r = analyse_frame(f, *c, p1_platform, &analysis[(*c).min(6)], calibration);
                    r.truth_mm = truths[*c];
                    flag_light(&mut r, infos[(*c).min(6)], &light);
                    r
                })
                .collect();
            let saved = archive.as_ref().map(|(id, label, fr)| (*id, save_images(&images_root, label, fr)));
            let (moved, turned) = joined_move(mover.join());
            let hovered = hoverer.map(|h| {
                h.join().unwrap_or_else(|_| {
                    (Err(crate::hardware::xarm::ArmError::Protocol("the hover thread panicked".into())), Duration::ZERO)
                })
            });
            (moved, turned, p1_faces, saved, hovered)
        });
        self.parts.turn1_ms = ms(turned);
        use crate::station::interlock::Phase;
        let half = op == self.cfg.board.half_step_op;
        self.dev.interlock.end_turn(match (&moved, half) {
            (Err(_), _) => Phase::Unknown,
            (Ok(_), true) => Phase::HalfStep,
            (Ok(_), false) => Phase::FullStep,
        });
        self.parts.turn1_wait_ms = (ms(t0.elapsed()) - self.parts.turn1_ms).max(0.0);
        match hovered {
            Some((Ok(()), took)) => {
                // The way back from the last place (commanded at its end), until this step found
                // the arm over the pick: its travel, or more when it arrived before the turn.
                let arrived = t0 + took;
                let from = self.sorting.place_ended.take().filter(|&e| e <= arrived).unwrap_or(t0);
                self.parts.hover_ms = ms(arrived - from);
                self.sorting.at_hover = true;
            }
            Some((Err(e), _)) => {
                // The pick then starts from where the arm is, and meets the error again there.
                tracing::warn!("sorting arm: to the hover pose over the pick: {e}");
                self.sorting.at_hover = false;
            }
            None => {}
        }
        if moved.is_ok() {
            self.cameras.ready_at = self.dev.clock.elapsed();
        }
        if let Some((id, saved)) = saved {
            for (camera, r) in saved {
                let r = r.and_then(|path| self.db.set_face_image(id, camera, &path).map_err(|e| e.to_string()));
                if let Err(e) = r {
                    self.log("image", &e);
                }
            }
        }
        if let Some(o) = self.carousel.at(POINT1_POSITION) {
            let label = o.cube.label.clone();
            for f in &p1_faces {
                self.send(Event::FaceAnalysed {
                    cycle: self.cycle + 1,
                    label: label.clone(),
                    face: Box::new(f.clone()),
                });
            }
        }
        if let Some(o) = self.carousel.at_mut(POINT1_POSITION) {
            o.point1 = p1_faces;
            o.frames = frames.iter().filter(|(c, _)| *c <= 3).cloned().collect();
        }
        moved
    }
}

/// A move's result and its time since `t0`, on the move thread of a turn.
pub(super) type TimedMove = (Result<crate::hardware::MoveDone, crate::hardware::BoardError>, Duration);

/// The stage's stored operation `op`, timed from `t0` (run on a scoped thread beside the turn's
/// other work).
pub(super) fn timed_move(board: &mut dyn crate::hardware::Board, op: u8, timeout_ms: u64, t0: Instant) -> TimedMove {
    let r = board.move_op(op, timeout_ms);
    (r, t0.elapsed())
}

/// The move thread's result (a thread that panicked is a failed move).
pub(super) fn joined_move(r: std::thread::Result<TimedMove>) -> TimedMove {
    r.unwrap_or_else(|_| {
        (Err(crate::hardware::BoardError::Malformed("the move thread panicked".into())), Duration::ZERO)
    })
}

/// Writes a cube's frames as PNG under `root/LABEL/`; returns the path per camera.
pub(super) fn save_images(
    root: &Path,
    label: &str,
    frames: &[(usize, Arc<Frame>)],
) -> Vec<(usize, Result<String, String>)> {
    let dir: PathBuf = root.join(label);
    if let Err(e) = std::fs::create_dir_all(&dir) {
        return frames.iter().map(|(c, _)| (*c, Err(format!("{}: {e}", dir.display())))).collect();
    }
    frames
        .par_iter()
        .map(|(camera, f)| {
            let path = dir.join(format!("camera{camera}-face{}.png", station_face(*camera)));
            let r = crate::frame::write_image(f, &path, None)
                .map(|_| path.display().to_string())
                .map_err(|e| e.to_string());
            (*camera, r)
        })
        .collect()
}
