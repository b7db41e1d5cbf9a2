//! The gateway's two watches of a study's seats: every second, the heartbeats and the time limit
//! (`Watch::judge` decides, this does: the abort, the end of training, the participant's record);
//! and the liveliness of the instances that play the seats' runs (`Seat::lost` decides which
//! death concerns a seat; `Seat::carry_on` how its session goes on on a fresh instance).

use super::*;

/// What the heartbeat watch decided for one seat, done once its lock is released.
enum Due {
    /// The run, the abort of the attempt that plays (if one does), why.
    Abandon(RunId, Option<tutelage_schemas::ControlMsg>, String),
    TimeUp(RunId, u64),
}

impl Gateway {
    /// Every second until the bus closes: participants who left (no heartbeat for
    /// `abandon_after`) are recorded `abandoned` and their run, if it plays, is stopped with
    /// the reason; a participant whose study's time limit has passed has their training ended.
    pub async fn watch_seats(self: Arc<Self>) -> Result<(), BusError> {
        let mut tick = tokio::time::interval(Duration::from_secs(1));
        let time_limit = self
            .texts
            .as_ref()
            .and_then(|t| t.flow.time_limit_s)
            .map(|s| Duration::from_secs(s.into()));
        let watch = seats::Watch {
            abandon_after: self.abandon_after,
            time_limit,
        };
        loop {
            tick.tick().await;
            let views: Vec<Arc<Mutex<RunView>>> =
                self.by_run.lock().unwrap().values().cloned().collect();
            let mut due = Vec::new();
            for view in views {
                let mut v = view.lock().unwrap();
                let (since_heartbeat, session_over, step) =
                    (v.seen.elapsed(), v.is_over(), v.step());
                let (training, time_up) = (v.in_training(), v.time_up);
                let run = v.run.clone();
                let Some(seat) = v.seat.as_mut() else {
                    continue;
                };
                let now = seats::SeatNow {
                    stage: seat.stage,
                    since_heartbeat,
                    teaching_for: seat.teaching_for(self.now_us()),
                    session_over,
                    training,
                    time_up,
                    attempt: seat.attempt,
                    step,
                };
                match watch.judge(&now) {
                    Some(seats::Verdict::Abandoned { playing, reason }) => {
                        seat.stage = Stage::Done;
                        let abort = playing.map(|a| seat.abandon(a, reason.clone()));
                        v.ended = Some(reason.clone());
                        v.changed();
                        due.push(Due::Abandon(run, abort, reason));
                    }
                    Some(seats::Verdict::TimeUp { step }) => {
                        v.time_up = true;
                        v.changed();
                        due.push(Due::TimeUp(run, step));
                    }
                    None => {}
                }
            }
            for d in due {
                match d {
                    Due::Abandon(run, abort, reason) => {
                        tracing::warn!(run = %run, reason = %reason, "participant left");
                        if let Some(msg) = abort {
                            self.bus.put(&keys::run(&run, Topic::Control), &msg)?;
                        }
                        let ended = ParticipantEvent::Ended {
                            how: "abandoned".into(),
                            completion_code: None,
                        };
                        if let Err(e) = self.record(&run, ended).await {
                            tracing::error!(run = %run, "recording that the participant left: {e}");
                        }
                    }
                    Due::TimeUp(run, step) => {
                        tracing::info!(run = %run, step, "the study's time limit: training ends");
                        if let Err((_, e)) = self
                            .send_from(
                                &run,
                                Said {
                                    end_training: true,
                                    step: Some(step),
                                    ..Said::default()
                                },
                            )
                            .await
                        {
                            tracing::error!(run = %run, "ending training at the time limit: {e}");
                        }
                        if let Err(e) = self.record(&run, ParticipantEvent::TimeUp).await {
                            tracing::error!(run = %run, "recording the time limit: {e}");
                        }
                    }
                }
            }
        }
    }

    /// Watches the liveliness of the instances that play the study's runs, until the bus
    /// closes. When a participant's environment, learner or recorder dies, their attempt is
    /// aborted and the session carried on by fresh instances ([`Gateway::carry_on`]); the page
    /// says it is reconnecting meanwhile. A recorder that dies once the session is over, before
    /// the participant moved on, is replaced too: the run's record may not be committed yet,
    /// and the fresh recorder gets it whole from the replayed attempt (or answers that it is
    /// recorded). When no fresh instance comes, the run is aborted with the reason, the page
    /// says so, and the participant goes on to the questionnaire and their completion code.
    pub async fn watch_players(self: Arc<Self>) -> Result<(), BusError> {
        if self.study.is_none() {
            return Ok(());
        }
        let (_alive, mut presence) = self.bus.presence(false).await?;
        while let Some((service, instance, alive)) = presence.recv().await {
            if alive {
                continue;
            }
            let views: Vec<Arc<Mutex<RunView>>> =
                self.by_run.lock().unwrap().values().cloned().collect();
            for view in views {
                let mut v = view.lock().unwrap();
                // Played to its end: only its record may still be missing (the recorder's).
                let finished = v.is_over() && v.ended.is_none();
                let stopped = v.ended.is_some();
                let Some(lost) = v
                    .seat
                    .as_ref()
                    .and_then(|seat| seat.lost(service, &instance, finished, stopped))
                else {
                    continue;
                };
                let (run, reason) = (v.run.clone(), lost.reason);
                tracing::error!(run = %run, reason = %reason, "a participant's run lost a player");
                self.bus
                    .put(&keys::run(&run, Topic::Control), &lost.abort)?;
                if lost.reconnecting {
                    v.reconnecting = true;
                    v.changed();
                }
                drop(v);
                tokio::spawn(
                    self.clone()
                        .carry_on(view, service, instance.clone(), reason),
                );
            }
        }
        Ok(())
    }

    /// Carries a person's session on after its `service` instance `dead` died: once a fresh
    /// instance is live (within [`RESUME_WAIT`]), the next attempt starts on it from the same
    /// seed with what the learner's decisions took ([`RunView::resume`]), and replays the
    /// session up to where the person is: the same decisions at the same times, so the same
    /// rows. Then the session goes on with the person. Without a fresh instance, or without
    /// every decision heard, the run stays aborted ([`Gateway::stop_for_fault`]).
    async fn carry_on(
        self: Arc<Self>,
        view: Arc<Mutex<RunView>>,
        service: Service,
        dead: String,
        reason: String,
    ) {
        let deadline = Instant::now() + RESUME_WAIT;
        let fresh = loop {
            let found = tutelage_bus::discover(&self.bus.session, Duration::from_millis(500))
                .await
                .unwrap_or_default();
            if let Some(i) = found
                .get(&service)
                .and_then(|all| all.iter().find(|i| **i != dead))
            {
                break Some(i.clone());
            }
            if Instant::now() >= deadline {
                break None;
            }
            tokio::time::sleep(Duration::from_millis(200)).await;
        };
        let (run, attempt) = {
            let mut v = view.lock().unwrap();
            let resume = v.resume();
            let Some(seat) = v.seat.as_mut() else {
                return;
            };
            let replayed = resume.as_ref().map_or(0, |r| r.decided_us.len());
            let msg = match seat.carry_on(service, fresh, resume, &reason) {
                Ok(msg) => msg,
                Err(why) => {
                    drop(v);
                    tracing::error!(run = %view.lock().unwrap().run, "a participant's session not carried on: {why}");
                    self.stop_for_fault(&view, &why);
                    return;
                }
            };
            let (run, attempt) = (seat.spec.run.clone(), seat.attempt);
            let instance = seat.assignment[&service].clone();
            if let Err(e) = self.bus.put(&keys::run(&run, Topic::Control), &msg) {
                drop(v);
                self.stop_for_fault(&view, &format!("{reason}, and the new start failed: {e}"));
                return;
            }
            tracing::info!(run = %run, attempt, replayed, fresh = %instance, "a participant's session carried on by a fresh {}", service.as_str());
            (run, attempt)
        };
        // The new attempt must reach where the person is; a session still reconnecting after
        // [`RESUME_WAIT`] is ended, not left hanging.
        let deadline = Instant::now() + RESUME_WAIT;
        while Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(200)).await;
            let v = view.lock().unwrap();
            // Back; over; or carried on again (another death): not this watch's to end.
            let later = v.seat.as_ref().is_some_and(|s| s.attempt != attempt);
            if !v.reconnecting || v.is_over() || later {
                return;
            }
        }
        let Some((msg, why)) = view
            .lock()
            .unwrap()
            .seat
            .as_ref()
            .map(|seat| seat.not_back(service, &reason))
        else {
            return;
        };
        tracing::error!(run = %run, attempt, "{why}");
        let _ = self.bus.put(&keys::run(&run, Topic::Control), &msg);
        self.stop_for_fault(&view, &why);
    }

    /// Ends a participant's session for a fault: the page says so, and they go on to the
    /// questionnaire and the code.
    fn stop_for_fault(&self, view: &Mutex<RunView>, reason: &str) {
        let mut v = view.lock().unwrap();
        if let Some(seat) = v.seat.as_mut() {
            seat.stage = Stage::After;
        }
        v.ended = Some(format!(
            "Sophie's program stopped ({reason}), so this session cannot go on. Thank you: please continue."
        ));
        v.stopped_by_fault = true;
        v.reconnecting = false;
        v.changed();
    }
}
