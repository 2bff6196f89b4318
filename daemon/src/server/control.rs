//! Control requests (status, open, close, swap) and model swaps: a new model is loaded and
//! checked off the serving path and takes over between two steps; a bad one is refused by name
//! and the running model kept.

use super::*;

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
            let req = match self.control.receive() {
                Ok(Some(r)) => r,
                Ok(None) => return,
                Err(e) => {
                    warn!("control receive failed: {e:?}");
                    return;
                }
            };
            let h = *req.user_header();
            let refuse = |h: &mut ControlReplyHeader, code: ErrorCode, msg: &str| {
                h.status = Status::Error as u32;
                h.error = code as u32;
                write_str(&mut h.message, msg);
            };
            if h.layout_version != LAYOUT_VERSION {
                let msg = format!(
                    "layout version {} does not match the daemon's {LAYOUT_VERSION}",
                    h.layout_version
                );
                warn!("{msg}");
                self.reply_control(req, |r| refuse(r, ErrorCode::WrongVersion, &msg));
                continue;
            }
            match ControlKind::from_u32(h.kind) {
                Some(ControlKind::Open) => {
                    let result = self.open_session(&h, req.payload());
                    match result {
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
                    }
                }
                Some(ControlKind::Close) => {
                    let before = self.slots.len();
                    self.slots.retain(|s| s.session.id != h.session);
                    if let Some(d) = self.dataset.as_mut() {
                        d.close(h.session);
                    }
                    if self.slots.len() < before {
                        info!(session = h.session, "session closed");
                        self.reply_control(req, |r| write_str(&mut r.message, "session closed"));
                    } else {
                        let msg = format!("session {} is not open", h.session);
                        self.reply_control(req, |r| refuse(r, ErrorCode::UnknownSession, &msg));
                    }
                }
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
                Some(ControlKind::Swap) => {
                    let name = read_str(&h.name);
                    let path = if name.contains('/') {
                        PathBuf::from(&name)
                    } else {
                        self.cfg.model_dir.join(&name)
                    };
                    if name.is_empty() {
                        self.stats.counters.swaps_refused += 1;
                        let msg = "header field `name` is empty: name the model to swap in";
                        self.reply_control(req, |r| refuse(r, ErrorCode::BadModel, msg));
                    } else if let Err(msg) = self.begin_swap(path) {
                        self.stats.counters.swaps_refused += 1;
                        self.reply_control(req, |r| refuse(r, ErrorCode::BadModel, &msg));
                    } else if let Some(s) = self.swap.as_mut() {
                        s.req = Some(req);
                    }
                }
                None => {
                    let msg = format!("header field `kind` = {} is not a control request", h.kind);
                    self.reply_control(req, |r| refuse(r, ErrorCode::BadHeader, &msg));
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
        if c.max_agents == 0 || c.max_agents > self.cfg.max_agents {
            return Err((
                ErrorCode::BadHeader,
                format!(
                    "config field `max_agents` = {} is not in 1..={}",
                    c.max_agents, self.cfg.max_agents
                ),
            ));
        }
        if c.signal_slots as usize > MAX_SIGNAL_SLOTS {
            return Err((
                ErrorCode::BadHeader,
                format!(
                    "config field `signal_slots` = {} exceeds {MAX_SIGNAL_SLOTS}",
                    c.signal_slots
                ),
            ));
        }
        if !(c.dt.is_finite() && (c.dt - crate::schema::DT).abs() < 1e-4) {
            return Err((
                ErrorCode::BadHeader,
                format!(
                    "config field `dt` = {} s; the models are trained for {} s steps",
                    c.dt,
                    crate::schema::DT
                ),
            ));
        }
        for (field, v) in [("origin_x", c.origin_x), ("origin_y", c.origin_y)] {
            if !(v.is_finite() && v.abs() < 1e9) {
                return Err((
                    ErrorCode::BadHeader,
                    format!("config field `{field}` = {v} is not a world coordinate in metres"),
                ));
            }
        }
        let index =
            MapIndex::build(map, c.signal_slots).map_err(|e| (ErrorCode::BadMap, e.to_string()))?;
        let id = self.next_session;
        self.next_session += 1;
        let name = read_str(&h.name);
        for r in &index.repairs {
            warn!(session = id, %name, "map: {r}");
        }
        let message = match index.repairs.as_slice() {
            [] => "session open".to_string(),
            repairs => format!(
                "session open; {} degenerate lane(s) kept as short segments: {}",
                repairs.len(),
                repairs
                    .iter()
                    .map(|r| format!("{} ({:.2} m)", r.lane, r.length))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        };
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
        self.slots.push(Slot {
            session: Session::new(id, name, index, n, c.signal_slots as usize, c.dt),
            tracks: situation::Tracks::default(),
            situations: Vec::with_capacity(n),
            commands: vec![Command::none(); n],
            grid: AgentGrid::default(),
            controls: Vec::with_capacity(n),
            pending: None,
            refusal: None,
            times: StageTimes::default(),
            planner_split: PlannerSplit::default(),
            unassessed: Vec::with_capacity(n),
        });
        Ok(Opened {
            session: id,
            max_agents: c.max_agents,
            message,
        })
    }
}
