//! Control requests (status, open, close, swap) and model swaps: a new model is loaded and
//! checked off the serving path and takes over between two steps; a bad one is refused by name
//! and the running model kept.

use super::*;
use crate::scene::repair::LaneRepair;

/// A model being loaded off the serving path, and the request waiting for the outcome (none when
/// the watcher reloads the active file).
pub(super) struct PendingSwap {
    req: Option<ControlRequest>,
    path: PathBuf,
    /// The loader's outcome, polled between steps without waiting (see [`Mailbox`]).
    loaded: Arc<Mailbox<Result<OnnxMotion, ModelError>>>,
    loader: std::thread::JoinHandle<()>,
}

pub(super) fn modified(path: &Path) -> Option<SystemTime> {
    std::fs::metadata(path).and_then(|m| m.modified()).ok()
}

impl Server {
    /// Reloads the active model when its file was replaced (an export writes atomically).
    pub(super) fn watch_model(&mut self) {
        if self.swap.is_some() {
            return;
        }
        let Some((path, seen)) = &self.active else {
            return;
        };
        let now = modified(path);
        if now.is_some() && now != *seen {
            info!(path = %path.display(), "the active model's file changed: reloading it");
            let path = path.clone();
            self.active = Some((path.clone(), now));
            if let Err(e) = self.begin_swap(path) {
                warn!("reload refused: {e}");
            }
        }
    }

    /// Starts loading `path` on a thread of its own (validation and warm-up included).
    /// The request waiting for the outcome, if any, is attached by the caller.
    pub(super) fn begin_swap(&mut self, path: PathBuf) -> Result<(), String> {
        if let Some(s) = &self.swap {
            return Err(format!(
                "a swap to {} is in progress; try again when it is done",
                s.path.display()
            ));
        }
        if !path.is_file() {
            return Err(format!("no model file at {}", path.display()));
        }
        let lib = self
            .cfg
            .ort_lib
            .clone()
            .or_else(crate::config::find_ort_lib)
            .ok_or("no ONNX Runtime library (pass --ort-lib or set ORT_DYLIB_PATH)")?;
        let env = init_runtime(&lib).map_err(|e| e.to_string())?;
        let settings = OrtSettings {
            intra_threads: self.cfg.threads,
            spinning: false,
        };
        let loaded = Arc::new(Mailbox::default());
        let theirs = loaded.clone();
        let load_path = path.clone();
        let loader = std::thread::Builder::new()
            .name("hilod-model-load".into())
            .spawn(move || {
                let _ = theirs.put(OnnxMotion::load(env, &load_path, settings));
            })
            .map_err(|e| format!("cannot start the loader thread: {e}"))?;
        info!(path = %path.display(), "loading a model to swap in");
        self.swap = Some(PendingSwap {
            req: None,
            path,
            loaded,
            loader,
        });
        Ok(())
    }

    /// Switches to a model that finished loading, or reports why it cannot serve.
    pub(super) fn finish_swap(&mut self) {
        let Some(s) = &self.swap else {
            return;
        };
        let outcome = match s.loaded.take() {
            Some(r) => r.map_err(|e| e.to_string()),
            // Finished without a result: it panicked.
            None if s.loader.is_finished() && !s.loaded.is_full() => {
                Err("the loader thread died".to_string())
            }
            None => return,
        };
        let s = self.swap.take().expect("checked above: this is a bug");
        let old = read_str(&self.motion_id);
        match outcome {
            Ok(model) => {
                let worker =
                    MotionWorker::spawn(Box::new(model) as Box<dyn MotionModel>, self.model_nice);
                write_str(&mut self.motion_id, worker.id());
                if let Some(previous) = self.worker.replace(worker) {
                    // Its thread may still be finishing a late run: let it end off this thread.
                    std::thread::spawn(move || drop(previous));
                }
                if self.spare.is_none() {
                    self.spare = Some(Job::new());
                }
                self.stats.counters.swaps += 1;
                self.active = Some((s.path.clone(), modified(&s.path)));
                let new = read_str(&self.motion_id);
                info!(model = %new, previous = %old, "swapped the motion model");
                if let Some(req) = s.req {
                    let msg = format!("swapped to {new} (was {old})");
                    self.reply_control(req, |r| write_str(&mut r.message, &msg));
                }
            }
            Err(msg) => {
                self.stats.counters.swaps_refused += 1;
                warn!(path = %s.path.display(), "model refused, {old} keeps serving: {msg}");
                if let Some(req) = s.req {
                    let msg = format!("refused, {old} keeps serving: {msg}");
                    self.reply_control(req, |r| {
                        r.status = Status::Error as u32;
                        r.error = ErrorCode::BadModel as u32;
                        write_str(&mut r.message, &msg);
                    });
                }
            }
        }
    }

    pub(super) fn reply_control(
        &self,
        req: ControlRequest,
        fill: impl FnOnce(&mut ControlReplyHeader),
    ) {
        let mut h = ControlReplyHeader {
            sessions: self.slots.len() as u32,
            budget_us: self.cfg.budget.as_micros() as u32,
            motion_model: self.motion_id,
            policy_model: self.policy_id,
            ..ControlReplyHeader::default()
        };
        fill(&mut h);
        match req.loan_slice_uninit(0) {
            Ok(mut r) => {
                *r.user_header_mut() = h;
                let r = r.write_from_fn(|_| 0u8);
                if let Err(e) = r.send() {
                    warn!("control reply not delivered: {e:?}");
                }
            }
            Err(e) => warn!("cannot loan a control reply: {e:?}"),
        }
    }

    pub(super) fn serve_control(&mut self) {
        loop {
            match self.control.receive() {
                Ok(Some(req)) => self.serve_control_request(req),
                Ok(None) => return,
                Err(e) => {
                    warn!("control receive failed: {e:?}");
                    return;
                }
            }
        }
    }

    fn serve_control_request(&mut self, req: ControlRequest) {
        let h = *req.user_header();
        if h.layout_version != LAYOUT_VERSION {
            let msg = format!(
                "layout version {} does not match the daemon's {LAYOUT_VERSION}",
                h.layout_version
            );
            warn!("{msg}");
            self.reply_control(req, |r| refuse(r, ErrorCode::WrongVersion, &msg));
            return;
        }
        match ControlKind::from_u32(h.kind) {
            Some(ControlKind::Open) => match self.open_session(&h, req.payload()) {
                Ok(opened) => self.reply_control(req, |r| {
                    r.session = opened.session;
                    r.max_agents = opened.max_agents;
                    r.sessions += 1;
                    write_str(&mut r.message, &opened.message);
                }),
                Err((code, msg)) => {
                    warn!(name = %read_str(&h.name), "session refused: {msg}");
                    self.reply_control(req, |r| refuse(r, code, &msg));
                }
            },
            Some(ControlKind::Close) => self.close_session(req, h.session),
            Some(ControlKind::Status) => {
                let counters = self.stats.counters(self.slots.len());
                let msg = format!(
                    "model={} late={} fallback={:.4}",
                    read_str(&self.motion_id),
                    counters.late,
                    counters.fallback_fraction()
                );
                self.reply_control(req, |r| {
                    r.counters = counters;
                    write_str(&mut r.message, &msg);
                });
            }
            Some(ControlKind::Swap) => self.swap_on_request(req, &read_str(&h.name)),
            None => {
                let msg = format!("header field `kind` = {} is not a control request", h.kind);
                self.reply_control(req, |r| refuse(r, ErrorCode::BadHeader, &msg));
            }
        }
    }

    fn close_session(&mut self, req: ControlRequest, session: u64) {
        let before = self.slots.len();
        self.slots.retain(|s| s.session.id != session);
        // A step still waiting is dropped with its session, unanswered.
        self.queue.take(session);
        if let Some(d) = self.dataset.as_mut() {
            d.close(session);
        }
        if self.slots.len() < before {
            info!(session, "session closed");
            self.reply_control(req, |r| write_str(&mut r.message, "session closed"));
        } else {
            let msg = format!("session {session} is not open");
            self.reply_control(req, |r| refuse(r, ErrorCode::UnknownSession, &msg));
        }
    }

    /// `hiloctl swap NAME`: a bare name is looked up in `--model-dir`; the reply waits for the
    /// load's outcome (see [`Server::finish_swap`]).
    fn swap_on_request(&mut self, req: ControlRequest, name: &str) {
        let path = if name.contains('/') {
            PathBuf::from(name)
        } else {
            self.cfg.model_dir.join(name)
        };
        let refused = if name.is_empty() {
            Err("header field `name` is empty: name the model to swap in".to_string())
        } else {
            self.begin_swap(path)
        };
        match refused {
            Err(msg) => {
                self.stats.counters.swaps_refused += 1;
                self.reply_control(req, |r| refuse(r, ErrorCode::BadModel, &msg));
            }
            Ok(()) => {
                if let Some(s) = self.swap.as_mut() {
                    s.req = Some(req);
                }
            }
        }
    }

    /// Opens a session: validates the configuration, builds the map (repairing degenerate lanes,
    /// each logged) and allocates the session's state.
    pub(super) fn open_session(
        &mut self,
        h: &ControlHeader,
        map: &[MapElement],
    ) -> Result<Opened, (ErrorCode, String)> {
        let c = h.config;
        if self.slots.len() >= self.cfg.max_sessions {
            return Err((
                ErrorCode::NoCapacity,
                format!("{} sessions already open", self.slots.len()),
            ));
        }
        check_session_config(&c, self.cfg.max_agents)?;
        let index =
            MapIndex::build(map, c.signal_slots).map_err(|e| (ErrorCode::BadMap, e.to_string()))?;
        let id = self.next_session;
        self.next_session += 1;
        let name = read_str(&h.name);
        for r in &index.repairs {
            warn!(session = id, %name, "map: {r}");
        }
        let message = opened_message(&index.repairs);
        info!(
            session = id,
            %name,
            lanes = index.len(),
            max_agents = c.max_agents,
            origin_x = c.origin_x,
            origin_y = c.origin_y,
            "session open"
        );
        let n = c.max_agents as usize;
        let session = Session::new(id, name, index, n, c.signal_slots as usize, c.dt);
        self.slots.push(Slot::new(session, n));
        Ok(Opened {
            session: id,
            max_agents: c.max_agents,
            message,
        })
    }
}

/// Marks a control reply as a refusal with `code` and `msg`.
fn refuse(h: &mut ControlReplyHeader, code: ErrorCode, msg: &str) {
    h.status = Status::Error as u32;
    h.error = code as u32;
    write_str(&mut h.message, msg);
}

/// Refuses a session configuration that cannot be served, naming the field.
fn check_session_config(c: &SessionConfig, max_agents: u32) -> Result<(), (ErrorCode, String)> {
    let bad = |msg: String| Err((ErrorCode::BadHeader, msg));
    if c.max_agents == 0 || c.max_agents > max_agents {
        return bad(format!(
            "config field `max_agents` = {} is not in 1..={max_agents}",
            c.max_agents
        ));
    }
    if c.signal_slots as usize > MAX_SIGNAL_SLOTS {
        return bad(format!(
            "config field `signal_slots` = {} exceeds {MAX_SIGNAL_SLOTS}",
            c.signal_slots
        ));
    }
    if !(c.dt.is_finite() && (c.dt - crate::schema::DT).abs() < 1e-4) {
        return bad(format!(
            "config field `dt` = {} s; the models are trained for {} s steps",
            c.dt,
            crate::schema::DT
        ));
    }
    for (field, v) in [("origin_x", c.origin_x), ("origin_y", c.origin_y)] {
        if !(v.is_finite() && v.abs() < 1e9) {
            return bad(format!(
                "config field `{field}` = {v} is not a world coordinate in metres"
            ));
        }
    }
    Ok(())
}

/// The open reply's message: "session open", with the map's repairs when there were any.
fn opened_message(repairs: &[LaneRepair]) -> String {
    if repairs.is_empty() {
        return "session open".to_string();
    }
    let listed: Vec<String> = repairs
        .iter()
        .map(|r| format!("{} ({:.2} m)", r.lane, r.length))
        .collect();
    format!(
        "session open; {} degenerate lane(s) kept as short segments: {}",
        repairs.len(),
        listed.join(", ")
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::repair::Toward;

    fn config() -> SessionConfig {
        SessionConfig {
            max_agents: 64,
            signal_slots: 4,
            dt: crate::schema::DT,
            origin_x: 100.0,
            origin_y: -50.0,
            ..SessionConfig::default()
        }
    }

    #[test]
    fn a_servable_configuration_is_accepted() {
        assert_eq!(check_session_config(&config(), 64), Ok(()));
    }

    #[test]
    fn each_bad_configuration_field_is_refused_by_name() {
        type Spoil = fn(&mut SessionConfig);
        let cases: [(&str, Spoil); 6] = [
            ("max_agents", |c| c.max_agents = 0),
            ("max_agents", |c| c.max_agents = 65),
            ("signal_slots", |c| {
                c.signal_slots = MAX_SIGNAL_SLOTS as u32 + 1
            }),
            ("dt", |c| c.dt = 0.05),
            ("dt", |c| c.dt = f32::NAN),
            ("origin_y", |c| c.origin_y = f64::INFINITY),
        ];
        for (field, spoil) in cases {
            let mut c = config();
            spoil(&mut c);
            let (code, msg) = check_session_config(&c, 64).unwrap_err();
            assert_eq!(code, ErrorCode::BadHeader);
            assert!(msg.contains(&format!("`{field}`")), "{field}: {msg}");
        }
    }

    #[test]
    fn the_open_message_lists_each_repaired_lane() {
        assert_eq!(opened_message(&[]), "session open");
        let repairs = [
            LaneRepair {
                lane: "e1_0".into(),
                points: 1,
                length: 0.004,
                toward: Toward::Successor,
                neighbour: "e2_0".into(),
            },
            LaneRepair {
                lane: ":j_2_0".into(),
                points: 1,
                length: 0.0,
                toward: Toward::Nothing,
                neighbour: String::new(),
            },
        ];
        assert_eq!(
            opened_message(&repairs),
            "session open; 2 degenerate lane(s) kept as short segments: e1_0 (0.00 m), :j_2_0 (0.00 m)"
        );
    }
}
