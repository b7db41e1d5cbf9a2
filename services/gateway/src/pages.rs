//! The gateway's HTTP handlers, one per route of [`Gateway::router`], and the WebSocket that
//! pushes each observation to the teaching page: each parses what the page sent, asks the
//! gateway, and answers with a page or JSON.

use super::*;

fn page_or_refusal(r: Result<String, Refusal>) -> Response {
    match r {
        Ok(html) => Html(html).into_response(),
        Err((code, html)) => (code, Html(html)).into_response(),
    }
}

pub(super) async fn index(
    State(g): State<Arc<Gateway>>,
    Query(q): Query<HashMap<String, String>>,
) -> Response {
    if let Some(t) = &g.texts {
        let id = q.get(&t.flow.participant_param).map(String::as_str);
        Html(flow::consent(t, id)).into_response()
    } else {
        // A gateway for one run: the page of that run.
        match g.one_run.lock().unwrap().as_ref() {
            Some(t) => Redirect::to(&format!("/teach?token={t}")).into_response(),
            None => (StatusCode::NOT_FOUND, "no run is served here").into_response(),
        }
    }
}

#[derive(Deserialize)]
pub(super) struct JoinForm {
    agree: Option<String>,
    participant: Option<String>,
}

pub(super) async fn join(State(g): State<Arc<Gateway>>, body: axum::body::Bytes) -> Response {
    // A form (the consent page) or nothing at all (a script): without agreement, no run.
    let form: JoinForm = serde_urlencoded::from_bytes(&body).unwrap_or(JoinForm {
        agree: None,
        participant: None,
    });
    let agree = form.agree.as_deref() == Some("yes");
    let participant = form.participant.filter(|p| !p.is_empty());
    match g.join(agree, participant).await {
        Ok(t) => Redirect::to(&format!("/instructions?token={t}")).into_response(),
        Err((code, html)) => (code, Html(html)).into_response(),
    }
}

#[derive(Deserialize)]
pub(super) struct TokenQuery {
    token: String,
}

pub(super) async fn instructions(
    State(g): State<Arc<Gateway>>,
    Query(q): Query<TokenQuery>,
) -> Response {
    let r = g.view_or_refuse(&q.token).and_then(|_| {
        let t = g.texts.as_ref().ok_or_else(|| {
            refused(
                StatusCode::NOT_FOUND,
                "No study here",
                "This address serves no study.",
            )
        })?;
        Ok(flow::instructions(t, &q.token))
    });
    page_or_refusal(r)
}

pub(super) async fn begin(State(g): State<Arc<Gateway>>, Form(q): Form<TokenQuery>) -> Response {
    match g.begin(&q.token) {
        Ok(()) => Redirect::to(&format!("/teach?token={}", q.token)).into_response(),
        Err((code, html)) => (code, Html(html)).into_response(),
    }
}

pub(super) async fn questions(
    State(g): State<Arc<Gateway>>,
    Query(q): Query<TokenQuery>,
) -> Response {
    let Some(t) = g.texts.as_ref() else {
        return StatusCode::NOT_FOUND.into_response();
    };
    if t.flow.questions.is_empty() {
        return Redirect::to(&format!("/end?token={}", q.token)).into_response();
    }
    page_or_refusal(
        g.view_or_refuse(&q.token)
            .map(|_| flow::questions(t, &q.token, &[])),
    )
}

pub(super) async fn answers(
    State(g): State<Arc<Gateway>>,
    Form(form): Form<HashMap<String, String>>,
) -> Response {
    let Some(t) = g.texts.as_ref() else {
        return StatusCode::NOT_FOUND.into_response();
    };
    let token = form.get("token").cloned().unwrap_or_default();
    let view = match g.view_or_refuse(&token) {
        Ok(v) => v,
        Err((code, html)) => return (code, Html(html)).into_response(),
    };
    let run = view.lock().unwrap().run.clone();
    match flow::check_answers(t, &form) {
        Err(missing) => (
            StatusCode::BAD_REQUEST,
            Html(flow::questions(t, &token, &missing)),
        )
            .into_response(),
        Ok(given) => {
            for (question, answer) in given {
                if let Err(e) = g
                    .record(&run, ParticipantEvent::Answered { question, answer })
                    .await
                {
                    tracing::error!(run = %run, "recording an answer: {e}");
                    return page_or_refusal(Err(refused(StatusCode::SERVICE_UNAVAILABLE, "Your answers were not saved", format!("Your answers could not be saved ({e}). Please press the browser's back button and send them again."))));
                }
            }
            if let Some(seat) = view.lock().unwrap().seat.as_mut() {
                seat.answered = true;
            }
            Redirect::to(&format!("/end?token={token}")).into_response()
        }
    }
}

pub(super) async fn end(State(g): State<Arc<Gateway>>, Query(q): Query<TokenQuery>) -> Response {
    // The questionnaire comes before the code: a participant (or a script) who goes to the end
    // page with the questions unanswered is sent to them (the code was given after three
    // actions and no questionnaire, and the run counted).
    let questions = g
        .texts
        .as_ref()
        .is_some_and(|t| !t.flow.questions.is_empty());
    let unanswered = g.view(&q.token).is_some_and(|v| {
        v.lock()
            .unwrap()
            .seat
            .as_ref()
            .is_some_and(|s| s.stage == Stage::After && !s.answered)
    });
    if questions && unanswered {
        return Redirect::to(&format!("/questions?token={}", q.token)).into_response();
    }
    page_or_refusal(g.complete(&q.token).await)
}

pub(super) async fn state(State(g): State<Arc<Gateway>>, Query(q): Query<TokenQuery>) -> Response {
    match g.view(&q.token) {
        Some(v) => {
            let mut v = v.lock().unwrap();
            v.heard_from_page(g.now_us());
            Json(v.json()).into_response()
        }
        None => (StatusCode::NOT_FOUND, "unknown token").into_response(),
    }
}

/// A page's heartbeat.
pub(super) async fn alive(State(g): State<Arc<Gateway>>, Query(q): Query<TokenQuery>) -> Response {
    match g.view(&q.token) {
        Some(v) => {
            v.lock().unwrap().heard_from_page(g.now_us());
            StatusCode::NO_CONTENT.into_response()
        }
        None => (StatusCode::NOT_FOUND, "unknown token").into_response(),
    }
}

/// What a page posts when its WebSocket is down: its token and what the person said.
#[derive(Deserialize)]
pub(super) struct Posted {
    token: String,
    #[serde(flatten)]
    said: Said,
}

pub(super) async fn feedback(State(g): State<Arc<Gateway>>, Json(b): Json<Posted>) -> Response {
    let said = Said {
        end_training: false,
        ..b.said
    };
    match g.send(&b.token, said).await {
        Ok(()) => StatusCode::NO_CONTENT.into_response(),
        Err((code, e)) => (code, e).into_response(),
    }
}

pub(super) async fn test(State(g): State<Arc<Gateway>>, Json(b): Json<Posted>) -> Response {
    let said = Said {
        end_training: true,
        reward: None,
        guidance: None,
        ..b.said
    };
    match g.send(&b.token, said).await {
        Ok(()) => StatusCode::NO_CONTENT.into_response(),
        Err((code, e)) => (code, e).into_response(),
    }
}

pub(super) async fn ws(
    State(g): State<Arc<Gateway>>,
    Query(q): Query<TokenQuery>,
    upgrade: WebSocketUpgrade,
) -> Response {
    match g.view(&q.token) {
        Some(view) => {
            let Some(held) = SocketHeld::take(&g.sockets, &q.token) else {
                return listen::too_many("this page is already open in several windows: close one");
            };
            upgrade
                .max_message_size(4096)
                .on_upgrade(move |socket| async move {
                    push(g, q.token, view, socket).await;
                    drop(held);
                })
        }
        None => (StatusCode::NOT_FOUND, "unknown token").into_response(),
    }
}

/// One of a token's open WebSockets, counted while held.
pub(super) struct SocketHeld(Arc<Mutex<HashMap<String, usize>>>, String);

impl SocketHeld {
    fn take(sockets: &Arc<Mutex<HashMap<String, usize>>>, token: &str) -> Option<SocketHeld> {
        let mut s = sockets.lock().unwrap();
        let n = s.entry(token.to_owned()).or_default();
        if *n >= MAX_SOCKETS {
            return None;
        }
        *n += 1;
        Some(SocketHeld(sockets.clone(), token.to_owned()))
    }
}

impl Drop for SocketHeld {
    fn drop(&mut self) {
        let mut s = self.0.lock().unwrap();
        if let Some(n) = s.get_mut(&self.1) {
            *n -= 1;
            if *n == 0 {
                s.remove(&self.1);
            }
        }
    }
}

/// One page's WebSocket: the state pushed at every change, the page's feedback taken. Every
/// message from the page (it sends one a second at least) is its heartbeat.
async fn push(g: Arc<Gateway>, token: String, view: Arc<Mutex<RunView>>, mut socket: WebSocket) {
    let mut changes = view.lock().unwrap().changes();
    changes.mark_changed();
    loop {
        tokio::select! {
            changed = changes.changed() => {
                if changed.is_err() {
                    break;
                }
                let json = view.lock().unwrap().json().to_string();
                if socket.send(Message::Text(json.into())).await.is_err() {
                    break;
                }
            }
            msg = socket.recv() => {
                let text = match msg {
                    Some(Ok(Message::Text(t))) => t,
                    Some(Ok(Message::Ping(_) | Message::Pong(_) | Message::Binary(_))) => continue,
                    _ => break,
                };
                view.lock().unwrap().heard_from_page(g.now_us());
                let Ok(m) = serde_json::from_str::<Said>(&text) else {
                    continue;
                };
                if m.reward.is_none() && m.guidance.is_none() && !m.end_training {
                    continue;
                }
                if let Err((_, e)) = g.send(&token, m).await {
                    let refusal = serde_json::json!({ "refused": e }).to_string();
                    if socket.send(Message::Text(refusal.into())).await.is_err() {
                        break;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_token_gets_at_most_its_share_of_websockets_and_a_closed_one_makes_room() {
        let sockets: Arc<Mutex<HashMap<String, usize>>> = Arc::default();
        let held: Vec<SocketHeld> = (0..MAX_SOCKETS)
            .map(|_| SocketHeld::take(&sockets, "tok").expect("within the share"))
            .collect();
        assert!(SocketHeld::take(&sockets, "tok").is_none(), "one too many");
        assert!(
            SocketHeld::take(&sockets, "other").is_some(),
            "another token's own"
        );
        drop(held);
        assert!(SocketHeld::take(&sockets, "tok").is_some());
        assert_eq!(
            sockets.lock().unwrap().len(),
            0,
            "nothing kept of closed sockets"
        );
    }
}
