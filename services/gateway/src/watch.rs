//! The gateway's driver of a study's seats (`tutelage_orchestrate::seats`, where every rule of
//! time is decided): it hands each seat the moment, what the gateway heard of its run and who
//! is live on the bus, and does what the seat asks — its control messages onto the bus, and
//! the participant's record, the end of training, the page's "reconnecting" and the end of a
//! session stopped by a fault. It wakes when a seat says something is due (at most a second
//! apart) and at every change of the players' liveliness.

use super::*;
use tutelage_orchestrate::seats::{SeatEvent, Watch};

/// What a seat asked for that needs the bus or the database, done once its lock is released.
enum Due {
    Abandoned(String),
    TimeUp(u64),
}

impl Gateway {
    /// Drives the study's seats until the bus closes. Participants who left (no heartbeat for
    /// `abandon_after`) are recorded `abandoned` and their run, if it plays, is stopped with
    /// the reason; a participant whose time limit has passed has their training ended; when a
    /// participant's environment, learner or recorder dies, their attempt is aborted and the
    /// session carried on by a fresh instance (the page says it is reconnecting meanwhile), or,
    /// when none comes in time, ended with the reason, and the participant goes on to the
    /// questionnaire and their completion code.
    pub async fn watch_seats(self: Arc<Self>) -> Result<(), BusError> {
        if self.study.is_none() {
            return Ok(());
        }
        let watch = Watch {
            abandon_after: self.abandon_after,
            time_limit: self
                .texts
                .as_ref()
                .and_then(|t| t.flow.time_limit_s)
                .map(|s| Duration::from_secs(s.into())),
        };
        // Who is live, from the liveliness tokens (those live already, then every change).
        let (_alive, mut presence) = self.bus.presence(true).await?;
        let mut live: HashMap<Service, Vec<String>> = HashMap::new();
        loop {
            let now = self.now_us();
            let due = self
                .views()
                .iter()
                .filter_map(|v| v.lock().unwrap().seat.as_ref()?.poll_timeout(&watch))
                .min()
                .map_or(1_000_000, |at| at.saturating_sub(now).min(1_000_000));
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_micros(due)) => {}
                change = presence.recv() => {
                    let Some((service, instance, alive)) = change else {
                        return Ok(());
                    };
                    let instances = live.entry(service).or_default();
                    instances.retain(|i| *i != instance);
                    if alive {
                        instances.push(instance);
                    } else {
                        let now = self.now_us();
                        for view in self.views() {
                            let mut v = view.lock().unwrap();
                            let heard = v.heard();
                            if let Some(seat) = v.seat.as_mut() {
                                seat.handle_lost(now, service, &instance, &heard);
                            }
                        }
                    }
                }
            }
            let now = self.now_us();
            for view in self.views() {
                let (run, due) = {
                    let mut v = view.lock().unwrap();
                    let heard = v.heard();
                    let Some(mut seat) = v.seat.take() else {
                        continue;
                    };
                    seat.handle_timeout(now, &watch, &heard, &live, || v.resume());
                    let sent: Vec<_> = std::iter::from_fn(|| seat.poll_transmit()).collect();
                    let events: Vec<_> = std::iter::from_fn(|| seat.poll_event()).collect();
                    v.seat = Some(seat);
                    let run = v.run.clone();
                    for msg in &sent {
                        self.bus.put(&keys::run(&run, Topic::Control), msg)?;
                    }
                    let due: Vec<Due> = events
                        .into_iter()
                        .filter_map(|event| shown(&mut *v, event))
                        .collect();
                    (run, due)
                };
                for d in due {
                    self.do_due(&run, d).await;
                }
            }
        }
    }

    fn views(&self) -> Vec<Arc<Mutex<RunView>>> {
        self.by_run.lock().unwrap().values().cloned().collect()
    }

    /// What a seat asked for that takes the bus or the database.
    async fn do_due(&self, run: &RunId, due: Due) {
        match due {
            Due::Abandoned(reason) => {
                tracing::warn!(run = %run, reason = %reason, "participant left");
                let ended = ParticipantEvent::Ended {
                    how: "abandoned".into(),
                    completion_code: None,
                };
                if let Err(e) = self.record(run, ended).await {
                    tracing::error!(run = %run, "recording that the participant left: {e}");
                }
            }
            Due::TimeUp(step) => {
                tracing::info!(run = %run, step, "the study's time limit: training ends");
                let said = Said {
                    end_training: true,
                    step: Some(step),
                    ..Said::default()
                };
                if let Err((_, e)) = self.send_from(run, said).await {
                    tracing::error!(run = %run, "ending training at the time limit: {e}");
                }
                if let Err(e) = self.record(run, ParticipantEvent::TimeUp).await {
                    tracing::error!(run = %run, "recording the time limit: {e}");
                }
            }
        }
    }
}

/// A seat's event as its page shows it; what remains to be done with the bus or the database.
fn shown(v: &mut RunView, event: SeatEvent) -> Option<Due> {
    let run = v.run.clone();
    v.changed();
    match event {
        SeatEvent::Abandoned { reason } => {
            v.ended = Some(reason.clone());
            Some(Due::Abandoned(reason))
        }
        SeatEvent::TimeUp { step } => Some(Due::TimeUp(step)),
        SeatEvent::Lost {
            reason,
            reconnecting,
        } => {
            tracing::error!(run = %run, reason = %reason, "a participant's run lost a player");
            v.reconnecting |= reconnecting;
            None
        }
        SeatEvent::CarriedOn {
            service,
            instance,
            attempt,
        } => {
            tracing::info!(run = %run, attempt, fresh = %instance, "a participant's session carried on by a fresh {}", service.as_str());
            None
        }
        SeatEvent::Stopped { reason } => {
            tracing::error!(run = %run, "a participant's session stopped: {reason}");
            v.stop_for_fault(&reason);
            None
        }
    }
}
