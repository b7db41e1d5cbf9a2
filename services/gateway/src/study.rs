//! A study's participants at the gateway: balanced randomization ([`Study`]), joining (consent
//! committed before anything starts), beginning, the participant's records (committed by the
//! recorder of their run, or by another when it is gone), their seats given back when the study
//! opens again on its database, and the end of their part. What a seat is and what is decided
//! for it are `tutelage_orchestrate::seats`; this does the I/O.

use super::*;

/// A study: the experiment whose conditions participants are assigned to.
pub struct Study {
    pub experiment: tutelage_schemas::experiment::Experiment,
    /// Participants per condition so far.
    counts: HashMap<String, u32>,
    rng: rand_chacha::ChaCha8Rng,
    next: u32,
    /// When the study was opened (seconds since 1970): part of every participant's run id, so
    /// that a study restarted on the same database never reuses an id.
    opened: u64,
}

impl Study {
    pub fn new(experiment: tutelage_schemas::experiment::Experiment) -> Self {
        let rng = rand_chacha::ChaCha8Rng::seed_from_u64(tutelage_schemas::seed::derive(
            experiment.seed,
            "study",
        ));
        Study {
            experiment,
            counts: HashMap::new(),
            rng,
            next: 0,
            opened: tutelage_bus::now_us() / 1_000_000,
        }
    }

    /// Balanced randomization: a condition among those with the fewest participants so far.
    pub fn assign(&mut self) -> (String, u32) {
        let names: Vec<String> = self
            .experiment
            .conditions
            .iter()
            .map(|c| c.name.clone())
            .collect();
        let open = seats::least_filled(&names, &self.counts);
        let pick = open[self.rng.gen_range(0..open.len())].to_owned();
        *self.counts.entry(pick.clone()).or_default() += 1;
        self.next += 1;
        (pick, self.next - 1)
    }
}

/// Why a recorder did not commit a participant's record.
enum Asked {
    /// It answered that it will not (it says why): asking another would not help.
    Refused(String),
    /// Nothing answered: it is gone, or stuck.
    Absent(String),
}

impl Gateway {
    /// Commits a participant's event in the database of the recorder that records their run:
    /// `Ok` once it is committed. When that recorder is gone (it died; a study opened again
    /// finds another), the event goes to a live recorder, which becomes the seat's; one that
    /// writes another database refuses it (it holds no consent of the run), so nothing is
    /// recorded in the wrong file. It waits up to [`seats::RESUME_WAIT`] for a recorder to come
    /// (`tutelage up` starts one again within a second).
    pub(crate) async fn record(&self, run: &RunId, event: ParticipantEvent) -> Result<(), String> {
        let view = self.view_of(run).ok_or("no such participant")?;
        let (study, condition, mut recorder) = {
            let v = view.lock().unwrap();
            let seat = v.seat.as_ref().ok_or("not a study's participant")?;
            (
                seat.spec.experiment.clone(),
                seat.spec.condition.clone(),
                seat.recorder().to_owned(),
            )
        };
        let record = ParticipantRecord {
            run: run.clone(),
            study,
            condition,
            event,
            at_us: tutelage_bus::now_us(),
        };
        let deadline = Instant::now() + seats::RESUME_WAIT;
        let mut gone = Vec::new();
        loop {
            match self.ask_recorder(&recorder, &record).await {
                Ok(()) => break,
                Err(Asked::Refused(why)) => return Err(why),
                Err(Asked::Absent(why)) => {
                    gone.push(recorder.clone());
                    let next = loop {
                        let found =
                            tutelage_bus::discover(&self.bus.session, Duration::from_millis(300))
                                .await
                                .unwrap_or_default();
                        let live = found.get(&Service::Recorder).into_iter().flatten();
                        if let Some(i) = live.into_iter().find(|i| !gone.contains(i)) {
                            break Some(i.clone());
                        }
                        if Instant::now() >= deadline {
                            break None;
                        }
                        tokio::time::sleep(Duration::from_millis(200)).await;
                    };
                    let Some(next) = next else {
                        return Err(why);
                    };
                    tracing::warn!(run = %run, gone = %recorder, to = %next, "the participant's recorder is gone ({why}): their record goes to a live one");
                    recorder = next;
                }
            }
        }
        let mut v = view.lock().unwrap();
        if let Some(seat) = v.seat.as_mut() {
            if seat.recorder() != recorder {
                seat.assignment.insert(Service::Recorder, recorder);
            }
        }
        Ok(())
    }

    /// Asks `recorder` to commit `record`.
    async fn ask_recorder(&self, recorder: &str, record: &ParticipantRecord) -> Result<(), Asked> {
        let asked = std::time::Instant::now();
        let replies = self
            .bus
            .session
            .get(keys::participant_query(recorder, &record.run))
            .payload(codec::encode(record))
            .timeout(RECORD_WAIT)
            .await
            .map_err(|e| Asked::Absent(e.to_string()))?;
        match replies.recv_async().await {
            Ok(reply) => match reply.result() {
                Ok(_) => Ok(()),
                Err(e) => Err(Asked::Refused(format!(
                    "the recorder refused it: {}",
                    e.payload().try_to_string().unwrap_or_default()
                ))),
            },
            // The query ends at once when nobody on the bus answers that key.
            Err(_) if asked.elapsed() < RECORD_WAIT => Err(Asked::Absent(format!(
                "the study's recorder ({recorder}) is not on the bus (nothing answered; it may have died)"
            ))),
            Err(_) => Err(Asked::Absent(format!(
                "the study's recorder ({recorder}) did not answer within {} s",
                RECORD_WAIT.as_secs()
            ))),
        }
    }

    /// A participant agreed (`agree`) with their id from the link: their consent is committed,
    /// a seat and a condition are theirs; their token. Without agreement, nothing happens.
    pub(crate) async fn join(
        &self,
        agree: bool,
        participant: Option<String>,
    ) -> Result<String, Refusal> {
        let Some(study) = self.study.as_ref() else {
            return Err(refused(
                StatusCode::NOT_FOUND,
                "No study here",
                "This address serves no study.",
            ));
        };
        if !agree {
            return Err(refused(
                StatusCode::BAD_REQUEST,
                "Consent is needed",
                "You did not tick the box that says you agree to take part, so nothing was started and nothing was recorded. Go back to read the text and tick the box if you agree.",
            ));
        }
        if participant
            .as_ref()
            .is_some_and(|p| p.len() > tutelage_schemas::validate::MAX_PARTICIPANT_ID)
        {
            return Err(refused(StatusCode::BAD_REQUEST, "The link is not right", "The participant id in this link is too long. Please use the link the study gave you."));
        }
        if !self.joins.lock().unwrap().take() {
            tracing::warn!("participants join faster than people do; refused");
            return Err(refused(StatusCode::TOO_MANY_REQUESTS, "Please wait a moment", format!(
                "Too many people are starting at once (at most {JOIN_BURST} together, then {JOIN_RATE} a second): please try again in a moment."
            )));
        }
        let unavailable = |e: String| {
            refused(StatusCode::SERVICE_UNAVAILABLE, "The study cannot start now", format!("The study cannot start at the moment ({e}). Nothing was recorded. Please tell the experimenter."))
        };
        let (spec, consent_sha256) = {
            let mut s = study.lock().unwrap();
            let (condition, n) = s.assign();
            let e = &s.experiment;
            let c = e
                .conditions
                .iter()
                .find(|c| c.name == condition)
                .expect("assigned a condition of the study");
            let spec = e
                .participant_spec(c, n, s.opened)
                .map_err(|e| unavailable(format!("the participant's run id: {e}")))?;
            let texts = self.texts.as_ref().expect("a study has its texts");
            (spec, texts.consent_sha256.clone())
        };
        let condition = spec.condition.clone();
        let uncount = || {
            if let Some(n) = study.lock().unwrap().counts.get_mut(condition.as_str()) {
                *n = n.saturating_sub(1);
            }
        };
        let found = match tutelage_bus::discover(&self.bus.session, Duration::from_secs(1)).await {
            Ok(f) => f,
            Err(e) => {
                uncount();
                return Err(unavailable(e.to_string()));
            }
        };
        // Every service that plays a person's run must be up (the teacher is the person).
        let mut assignment = HashMap::new();
        for &s in spec.participants() {
            let Some(instance) = found.get(&s).and_then(|v| v.first().cloned()) else {
                uncount();
                return Err(unavailable(format!("no {} is running", s.as_str())));
            };
            assignment.insert(s, instance);
        }
        let run = spec.run.clone();
        let wait_ms = spec.protocol.pacing.wait_ms();
        let environment = spec.environment.clone();
        let seat = Seat::new(spec, assignment, self.now_us());
        let t = self
            .serve_run(run.clone(), &environment, wait_ms, Some(seat))
            .map_err(|e| unavailable(e.to_string()))?;
        let token_sha256 = flow::sha256_hex(t.as_bytes());
        let consented = ParticipantEvent::Consented {
            participant,
            consent_sha256,
            token_sha256: token_sha256.clone(),
        };
        if let Err(e) = self.record(&run, consented).await {
            self.runs.lock().unwrap().remove(&token_sha256);
            self.by_run.lock().unwrap().remove(&run);
            // Not a participant: the balance counts only those who are.
            uncount();
            return Err(unavailable(format!(
                "the consent could not be recorded: {e}"
            )));
        }
        tracing::info!(run = %run, "participant consented");
        Ok(t)
    }

    /// A study opened again on its database: every participant whose part is not over gets
    /// their seat back behind the same link (the record keeps the hash of each link's secret),
    /// with the run's feedback numbered on from the last recorded; balanced randomization goes
    /// on from the participants recorded. Returns how many seats were restored.
    pub async fn restore(&self, db: &std::path::Path) -> Result<usize, String> {
        let Some(study) = self.study.as_ref() else {
            return Ok(0);
        };
        if !db.exists() {
            return Ok(0);
        }
        let mut conn = tutelage_store::open_read_only(db)
            .await
            .map_err(|e| e.to_string())?;
        let name = study.lock().unwrap().experiment.name.clone();
        let sql = |e: tutelage_store::StoreError| e.to_string();
        let counts = tutelage_store::condition_counts(&mut conn, &name)
            .await
            .map_err(sql)?;
        let open = tutelage_store::open_seats(&mut conn, &name)
            .await
            .map_err(sql)?;
        let found = tutelage_bus::discover(&self.bus.session, Duration::from_secs(1))
            .await
            .map_err(|e| e.to_string())?;
        let live = |s: Service| found.get(&s).cloned().unwrap_or_default();
        {
            let mut s = study.lock().unwrap();
            for (c, n) in &counts {
                s.counts.insert(c.clone(), *n as u32);
            }
        }
        let mut restored = 0;
        for seat in open {
            let tutelage_store::OpenSeat {
                run_id: run,
                token_sha256,
                status,
                environment_instance: environment,
                learner_instance: learner,
                recorder_instance: recorder,
                attempt,
                last_seq,
                answers: answered,
            } = seat;
            let spec = {
                let s = study.lock().unwrap();
                let e = &s.experiment;
                // The spec its join built, from the run id's condition, number and opening.
                let spec = e
                    .parse_participant_run_id(&run)
                    .and_then(|(c, n, opened)| e.participant_spec(c, n, opened).ok());
                let Some(spec) = spec else {
                    tracing::warn!(run = %run, "a participant's run id of another shape: not resumed");
                    continue;
                };
                spec
            };
            let run_id = spec.run.clone();
            let recorded = |s: Service| match s {
                Service::Environment => environment.clone(),
                Service::Learner => learner.clone(),
                Service::Recorder => recorder.clone(),
                _ => None,
            };
            let given = match Seat::restore(
                spec,
                status.as_deref(),
                attempt.map(|a| a as u32),
                answered > 0,
                recorded,
                live,
                self.now_us(),
            ) {
                Ok(r) => r,
                Err(why) => {
                    tracing::warn!(run = %run_id, "a participant's seat not given back: {why}");
                    continue;
                }
            };
            let seat = given.seat;
            let mut v = RunView::new(
                seat.spec.run.clone(),
                &seat.spec.environment,
                seat.spec.protocol.pacing.wait_ms(),
            )
            .map_err(|e| e.to_string())?;
            v.seq = last_seq.unwrap_or(0) as u64;
            if let Some((msg, reason)) = given.aborted {
                // Nobody plays the run any more and this gateway did not hear its decisions, so
                // it cannot be rebuilt: it is aborted (recorded by the live recorder), and the
                // participant goes on to the questionnaire and their code.
                tracing::warn!(run = %run_id, reason = %reason, "a participant's run lost its services: aborted");
                self.bus
                    .put(&keys::run(&run_id, Topic::Control), &msg)
                    .map_err(|e| e.to_string())?;
                v.stop_for_fault(&reason);
            }
            v.seat = Some(seat);
            self.seat_view(&token_sha256, v);
            restored += 1;
        }
        Ok(restored)
    }

    /// The participant has read the instructions: their run starts (once, however often they
    /// press).
    pub(crate) fn begin(&self, token: &str) -> Result<(), Refusal> {
        let view = self.view_or_refuse(token)?;
        let mut v = view.lock().unwrap();
        let v = &mut *v;
        let Some(seat) = v.seat.as_mut() else {
            return Ok(());
        };
        let mut began = seat.clone();
        let Some(msg) = began.begin(self.now_us()) else {
            return Ok(());
        };
        self.bus
            .put(&keys::run(&seat.spec.run, Topic::Control), &msg)
            .map_err(|e| {
                refused(
                    StatusCode::SERVICE_UNAVAILABLE,
                    "The study cannot start now",
                    e.to_string(),
                )
            })?;
        // Begun only once its start is sent: a start the bus refused can be pressed again.
        *seat = began;
        v.seen = Instant::now();
        tracing::info!(run = %seat.spec.run, condition = %seat.spec.condition, "participant began");
        Ok(())
    }

    /// The participant's part is over: the end page, recorded as completed (once).
    pub(crate) async fn complete(&self, token: &str) -> Result<String, Refusal> {
        let texts = self.texts.as_ref().ok_or_else(|| {
            refused(
                StatusCode::NOT_FOUND,
                "No study here",
                "This address serves no study.",
            )
        })?;
        let view = self.view_or_refuse(token)?;
        let run = {
            let mut v = view.lock().unwrap();
            let run = v.run.clone();
            match v.seat.as_mut().map(|s| s.stage) {
                // Done once the completion is committed: until then a reload asks again.
                Some(Stage::After) => Some(run),
                Some(Stage::Done) if v.ended.is_some() && !v.stopped_by_fault => {
                    return Err(refused(StatusCode::CONFLICT, "This session was stopped", "Your session was stopped because its page was closed for too long. Please write to the experimenter named in the consent text."));
                }
                Some(Stage::Done) => None,
                _ => {
                    return Err(refused(
                        StatusCode::CONFLICT,
                        "Not yet",
                        "Sophie's session is not over yet: please go back to the teaching page.",
                    ))
                }
            }
        };
        if let Some(run) = run {
            let ended = ParticipantEvent::Ended {
                how: "completed".into(),
                completion_code: texts.flow.completion_code.clone(),
            };
            if let Err(e) = self.record(&run, ended).await {
                tracing::error!(run = %run, "recording the participant's completion: {e}");
                return Err(refused(StatusCode::SERVICE_UNAVAILABLE, "Your completion was not saved yet", format!("That you finished could not be saved just now ({e}). Nothing you did is lost: please reload this page in a minute to get your completion code.")));
            }
            if let Some(seat) = view.lock().unwrap().seat.as_mut() {
                seat.stage = Stage::Done;
            }
            tracing::info!(run = %run, "participant completed");
        }
        Ok(flow::end(texts))
    }
}
