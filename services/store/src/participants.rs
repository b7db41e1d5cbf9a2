//! A study's participants: their records (consent, answers, time limit, ending), each in its
//! own transaction and never overwritten, and the seats a study opened again gives back.

use crate::*;
use sqlx::SqliteConnection;

impl SqliteStore {
    /// Records one event of a study's participant, in its own transaction. The same event
    /// again is a no-op; one that contradicts what is recorded (another consent under the run,
    /// another answer to a question, another ending) is refused with the reason, and nothing
    /// recorded is changed. An answer or an ending needs the participant's consent first.
    pub async fn record_participant(
        &mut self,
        r: &tutelage_schemas::ParticipantRecord,
    ) -> Result<Result<(), String>, StoreError> {
        use tutelage_schemas::ParticipantEvent as E;
        let c = &mut self.conn;
        sqlx::query("BEGIN IMMEDIATE").execute(&mut *c).await?;
        let run = r.run.as_str();
        let at = r.at_us as i64;
        let result: Result<Result<(), String>, sqlx::Error> = async {
            let consented: Option<(String, String, Option<String>, String)> = sqlx::query_as(
                "SELECT study, condition, participant, consent_sha256 FROM participants WHERE run_id = ?",
            )
            .bind(run)
            .fetch_optional(&mut *c)
            .await?;
            Ok(match (&r.event, consented) {
                (E::Consented { participant, consent_sha256, token_sha256 }, None) => {
                    sqlx::query("INSERT INTO participants (run_id, study, condition, participant, consent_sha256, consented_us, token_sha256) VALUES (?, ?, ?, ?, ?, ?, ?)")
                        .bind(run).bind(&r.study).bind(&r.condition).bind(participant).bind(consent_sha256).bind(at).bind(token_sha256)
                        .execute(&mut *c).await?;
                    Ok(())
                }
                (E::Consented { participant, consent_sha256, .. }, Some(k)) => {
                    if (k.0.as_str(), k.1.as_str(), k.2.as_ref(), k.3.as_str())
                        == (r.study.as_str(), r.condition.as_str(), participant.as_ref(), consent_sha256.as_str())
                    {
                        Ok(())
                    } else {
                        Err(format!("run {run} already has another participant's consent; nothing was changed"))
                    }
                }
                (_, None) => Err(format!("run {run} has no recorded consent: nothing else of its participant is recorded")),
                (E::Answered { question, answer }, Some(_)) => {
                    let had: Option<(String,)> = sqlx::query_as("SELECT answer FROM answers WHERE run_id = ? AND question = ?")
                        .bind(run).bind(question).fetch_optional(&mut *c).await?;
                    match had {
                        None => {
                            sqlx::query("INSERT INTO answers (run_id, question, answer, answered_us) VALUES (?, ?, ?, ?)")
                                .bind(run).bind(question).bind(answer).bind(at)
                                .execute(&mut *c).await?;
                            Ok(())
                        }
                        Some((a,)) if &a == answer => Ok(()),
                        Some(_) => Err(format!("question {question:?} of run {run} is already answered otherwise; the first answer is kept")),
                    }
                }
                (E::TimeUp, Some(_)) => {
                    sqlx::query("UPDATE participants SET time_up_us = ? WHERE run_id = ? AND time_up_us IS NULL")
                        .bind(at).bind(run).execute(&mut *c).await?;
                    Ok(())
                }
                (E::Ended { how, completion_code }, Some(_)) => {
                    let had: (Option<String>, Option<String>) = sqlx::query_as("SELECT ended, completion_code FROM participants WHERE run_id = ?")
                        .bind(run).fetch_one(&mut *c).await?;
                    match had {
                        (None, _) => {
                            sqlx::query("UPDATE participants SET ended = ?, ended_us = ?, completion_code = ? WHERE run_id = ?")
                                .bind(how).bind(at).bind(completion_code).bind(run)
                                .execute(&mut *c).await?;
                            Ok(())
                        }
                        (Some(h), code) if &h == how && &code == completion_code => Ok(()),
                        (Some(h), _) => Err(format!("the participant of run {run} already ended ({h}); that is kept")),
                    }
                }
            })
        }
        .await;
        end_transaction(c, result).await
    }
}

/// How many participants each condition of `study` has had (balanced randomization goes on
/// from them when the study is opened again).
pub async fn condition_counts(
    c: &mut SqliteConnection,
    study: &str,
) -> Result<Vec<(String, i64)>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT condition, COUNT(*) FROM participants WHERE study = ? GROUP BY condition",
    )
    .bind(study)
    .fetch_all(c)
    .await?)
}

row! {
    /// A participant of `study` whose part is not over: what a study opened again needs to give
    /// them their seat back.
    #[derive(Debug)]
    pub struct OpenSeat {
        pub run_id: String,
        /// The hash of their link's secret.
        pub token_sha256: String,
        /// Their run's state (`None`: not begun).
        pub status: Option<String>,
        pub environment_instance: Option<String>,
        pub learner_instance: Option<String>,
        pub recorder_instance: Option<String>,
        pub attempt: Option<i64>,
        /// The last of their messages recorded (their next is numbered on from it).
        pub last_seq: Option<i64>,
        /// How many of the questionnaire's answers are recorded.
        pub answers: i64,
    }
}

pub async fn open_seats(
    c: &mut SqliteConnection,
    study: &str,
) -> Result<Vec<OpenSeat>, StoreError> {
    Ok(sqlx::query_as(
        "SELECT p.run_id, p.token_sha256, r.status, r.environment_instance, r.learner_instance, r.recorder_instance, r.attempt, \
         (SELECT MAX(f.seq) FROM feedback f WHERE f.run_id = p.run_id AND f.source = 'human') AS last_seq, \
         (SELECT COUNT(*) FROM answers a WHERE a.run_id = p.run_id) AS answers \
         FROM participants p LEFT JOIN runs r ON r.run_id = p.run_id WHERE p.study = ? AND p.ended IS NULL",
    )
    .bind(study)
    .fetch_all(c)
    .await?)
}
