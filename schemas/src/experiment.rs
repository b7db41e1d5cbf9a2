//! Experiment files: conditions × teachers × seeds, in TOML.
//!
//! A mistaken file is refused before anything runs, with the line and the reason: syntax and
//! shape errors come from the TOML parser with its position; semantic errors (an empty range,
//! a duplicate condition, a plugin that refuses its parameters) carry the line of the table
//! or key they are about. The README's "Experiment files" describes the format, and
//! `deploy/experiments/table1.toml` is the reference.

use crate::spec::{Pacing, Params, PluginSpec, SessionProtocol};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::ops::Range;
use toml::Spanned;

/// Why an experiment file was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("line {line}: {reason}")]
pub struct ExperimentError {
    pub line: usize,
    pub reason: String,
}

/// One condition: a name, the feedback strategy it runs and, when it is not the experiment's,
/// the learner that runs it.
#[derive(Debug, Clone, PartialEq)]
pub struct Condition {
    pub name: String,
    pub strategy: PluginSpec,
    /// The condition's own learner (`learner` and `learner_params` keys), if any.
    pub learner: Option<PluginSpec>,
    /// The line of its `learner` key (the condition's line when it has none).
    pub learner_line: usize,
    /// The line of the condition's table.
    pub line: usize,
    /// The lines of its `strategy` and `params` keys, for errors the strategy finds later.
    pub strategy_line: usize,
    pub params_line: usize,
}

/// A parsed experiment: every run it implies is `conditions × teachers × replicates`.
#[derive(Debug, Clone, PartialEq)]
pub struct Experiment {
    pub name: String,
    pub seed: u64,
    /// Teachers per condition; every condition meets the same teachers.
    pub teachers: u32,
    /// Sessions per teacher and condition, each with its own seed.
    pub replicates: u32,
    /// The condition the others are compared against.
    pub baseline: String,
    pub environment: PluginSpec,
    pub learner: PluginSpec,
    pub teacher_model: String,
    /// Ranges of the teacher model's parameters that override the default population.
    pub population: BTreeMap<String, (f64, f64)>,
    /// The teacher model's parameters that every teacher shares (`[teacher] params`: a Python
    /// teacher's class); part of each drawn teacher's spec, so of the plan's fingerprint.
    pub teacher_params: crate::spec::Params,
    pub protocol: SessionProtocol,
    pub conditions: Vec<Condition>,
    /// What a participant of a study goes through, around the teaching (`[study]`).
    pub study: Option<StudyFlow>,
    /// Lines of the plugins' `name` (or `model`) keys, for errors found when the plugins
    /// check their parameters (1 when the file leaves the section out).
    pub lines: Lines,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct Lines {
    pub environment: usize,
    pub learner: usize,
    pub teacher: usize,
    pub credit: usize,
}

/// A study's participant flow, from the `[study]` table: consent (the lab's own text), the
/// instructions, the teaching, an optional questionnaire, the debrief and the completion code.
/// The texts are files named relative to the study file; [`Experiment::parse`] reads no file,
/// so they are given here as the names written, with their lines.
#[derive(Debug, Clone, PartialEq)]
pub struct StudyFlow {
    pub consent: Named,
    pub instructions: Option<Named>,
    pub debrief: Option<Named>,
    pub questions: Vec<Question>,
    /// The code shown at the end, which the participant pastes into the recruitment platform.
    pub completion_code: Option<String>,
    /// Where the end page sends the participant (a recruitment platform's completion link).
    pub completion_url: Option<String>,
    /// The link's query parameter that carries the participant's id (Prolific: `PROLIFIC_PID`).
    pub participant_param: String,
    /// The longest a participant may teach: training ends then and the test follows.
    pub time_limit_s: Option<u32>,
    pub line: usize,
}

/// A file named in the study file, and the line that names it.
#[derive(Debug, Clone, PartialEq)]
pub struct Named {
    pub file: String,
    pub line: usize,
}

/// A question of the questionnaire after the teaching.
#[derive(Debug, Clone, PartialEq)]
pub struct Question {
    /// The answer's key in the database (`answers.question`).
    pub id: String,
    pub text: String,
    pub answer: AnswerKind,
    /// Whether the participant may leave it empty.
    pub optional: bool,
    pub line: usize,
}

#[derive(Debug, Clone, PartialEq)]
pub enum AnswerKind {
    /// Free text.
    Text,
    /// A whole number from `low` to `high`, the ends labelled.
    Scale {
        low: i32,
        high: i32,
        labels: Option<(String, String)>,
    },
    /// One of the choices.
    Choice(Vec<String>),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawStudy {
    consent: Option<Spanned<String>>,
    instructions: Option<Spanned<String>>,
    debrief: Option<Spanned<String>>,
    completion_code: Option<Spanned<String>>,
    completion_url: Option<Spanned<String>>,
    participant_param: Option<Spanned<String>>,
    time_limit_minutes: Option<Spanned<f64>>,
    #[serde(default)]
    question: Vec<Spanned<RawQuestion>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawQuestion {
    id: Spanned<String>,
    text: Spanned<String>,
    scale: Option<Spanned<(i32, i32)>>,
    labels: Option<Spanned<(String, String)>>,
    choices: Option<Spanned<Vec<String>>>,
    #[serde(default)]
    optional: bool,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPlugin {
    name: Spanned<String>,
    #[serde(default)]
    params: BTreeMap<String, crate::spec::Param>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTeacher {
    #[serde(default = "oracle")]
    model: Spanned<String>,
    #[serde(default)]
    population: BTreeMap<String, Spanned<(f64, f64)>>,
    /// The same for every teacher (a Python teacher's class); each teacher's own values are
    /// drawn from `population`.
    #[serde(default)]
    params: BTreeMap<String, crate::spec::Param>,
}

fn oracle() -> Spanned<String> {
    Spanned::new(0..0, "oracle".into())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSession {
    max_training_actions: Option<Spanned<u32>>,
    max_test_actions: Option<Spanned<u32>>,
    /// Real-time pacing: milliseconds to wait after each action. Absent: lockstep.
    wait_ms: Option<Spanned<u32>>,
    /// The credit-assignment rule and its parameters.
    credit: Option<Spanned<String>>,
    #[serde(default)]
    credit_params: BTreeMap<String, f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawCondition {
    name: Spanned<String>,
    strategy: Spanned<String>,
    params: Option<Spanned<BTreeMap<String, f64>>>,
    learner: Option<Spanned<String>>,
    learner_params: Option<Spanned<BTreeMap<String, f64>>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Raw {
    name: Spanned<String>,
    seed: u64,
    teachers: Spanned<u32>,
    #[serde(default = "one")]
    replicates: Spanned<u32>,
    baseline: Option<Spanned<String>>,
    environment: RawPlugin,
    learner: Option<RawPlugin>,
    teacher: Option<RawTeacher>,
    session: Option<RawSession>,
    study: Option<Spanned<RawStudy>>,
    condition: Spanned<Vec<Spanned<RawCondition>>>,
}

fn one() -> Spanned<u32> {
    Spanned::new(0..0, 1)
}

/// The 1-based line of a byte offset.
fn line_of(text: &str, span: Range<usize>) -> usize {
    text[..span.start.min(text.len())]
        .bytes()
        .filter(|b| *b == b'\n')
        .count()
        + 1
}

/// Checks a `[study]` table: every reason in words a study's author understands.
fn study_flow(text: &str, st: &Spanned<RawStudy>) -> Result<StudyFlow, ExperimentError> {
    let err = |span: Range<usize>, reason: String| ExperimentError {
        line: line_of(text, span),
        reason,
    };
    let r = st.get_ref();
    let named = |n: &Option<Spanned<String>>| {
        n.as_ref().map(|n| Named {
            file: n.get_ref().clone(),
            line: line_of(text, n.span()),
        })
    };
    let consent = named(&r.consent).ok_or_else(|| {
        err(
            st.span(),
            "[study] needs consent = \"FILE\": the consent text your ethics board approved, \
             which every participant reads and agrees to before the study starts"
                .into(),
        )
    })?;
    let mut questions: Vec<Question> = Vec::new();
    for q in &r.question {
        let rq = q.get_ref();
        let id = rq.id.get_ref().clone();
        if id.is_empty()
            || id.len() > 64
            || !id
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
        {
            return Err(err(rq.id.span(), format!("question id {id:?} must be 1 to 64 letters, digits, '_' or '-' (it names the answer in the database)")));
        }
        if questions.iter().any(|k| k.id == id) {
            return Err(err(
                rq.id.span(),
                format!("two questions have the id {id:?}: each answer needs its own"),
            ));
        }
        if rq.text.get_ref().trim().is_empty() {
            return Err(err(rq.text.span(), format!("question {id:?} has no text")));
        }
        let answer = match (&rq.scale, &rq.choices) {
            (Some(_), Some(c)) => {
                return Err(err(
                    c.span(),
                    format!("question {id:?} has both a scale and choices: give one"),
                ))
            }
            (Some(s), None) => {
                let (low, high) = *s.get_ref();
                if low >= high || high - low > 100 {
                    return Err(err(s.span(), format!("the scale of question {id:?} must be [low, high] with low below high (at most 100 apart), e.g. [1, 7]")));
                }
                AnswerKind::Scale {
                    low,
                    high,
                    labels: rq.labels.as_ref().map(|l| l.get_ref().clone()),
                }
            }
            (None, Some(c)) => {
                if c.get_ref().len() < 2 {
                    return Err(err(
                        c.span(),
                        format!("question {id:?} needs at least two choices"),
                    ));
                }
                AnswerKind::Choice(c.get_ref().clone())
            }
            (None, None) => {
                if let Some(l) = &rq.labels {
                    return Err(err(l.span(), format!("labels name the ends of a scale: question {id:?} has no scale = [low, high]")));
                }
                AnswerKind::Text
            }
        };
        questions.push(Question {
            id,
            text: rq.text.get_ref().clone(),
            answer,
            optional: rq.optional,
            line: line_of(text, q.span()),
        });
    }
    if let Some(u) = &r.completion_url {
        let url = u.get_ref();
        if !(url.starts_with("https://") || url.starts_with("http://")) {
            return Err(err(
                u.span(),
                format!("completion_url {url:?} must be a web address starting with https://"),
            ));
        }
    }
    if let Some(c) = &r.completion_code {
        let code = c.get_ref();
        if code.is_empty() || code.len() > 64 {
            return Err(err(
                c.span(),
                "completion_code must be 1 to 64 characters".into(),
            ));
        }
    }
    let participant_param = match &r.participant_param {
        Some(p) => {
            let v = p.get_ref();
            if v.is_empty()
                || v.len() > 64
                || !v
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
            {
                return Err(err(p.span(), format!("participant_param {v:?} must be the name of the link's parameter, e.g. \"PROLIFIC_PID\"")));
            }
            v.clone()
        }
        None => "participant".into(),
    };
    let time_limit_s = match &r.time_limit_minutes {
        Some(t) => {
            let m = *t.get_ref();
            if !(m.is_finite() && m > 0.0 && m <= 600.0) {
                return Err(err(
                    t.span(),
                    format!("time_limit_minutes = {m} must be more than 0 and at most 600"),
                ));
            }
            Some((m * 60.0).round().max(1.0) as u32)
        }
        None => None,
    };
    Ok(StudyFlow {
        consent,
        instructions: named(&r.instructions),
        debrief: named(&r.debrief),
        questions,
        completion_code: r.completion_code.as_ref().map(|c| c.get_ref().clone()),
        completion_url: r.completion_url.as_ref().map(|c| c.get_ref().clone()),
        participant_param,
        time_limit_s,
        line: line_of(text, st.span()),
    })
}

impl Experiment {
    pub fn parse(text: &str) -> Result<Experiment, ExperimentError> {
        let raw: Raw = toml::from_str(text).map_err(|e| ExperimentError {
            line: e.span().map_or(1, |s| line_of(text, s)),
            reason: e.message().trim().to_owned(),
        })?;
        let err = |span: Range<usize>, reason: String| ExperimentError {
            line: line_of(text, span),
            reason,
        };

        // No dot in a name: a run id is `{experiment}.{condition}.…`, and with dots `a.b` +
        // `undo` and `a` + `b.undo` would name the same runs.
        let plain = |n: &str| crate::ids::RunId::new(n.to_owned()).is_ok() && !n.contains('.');
        let name = raw.name.get_ref().clone();
        if !plain(&name) || name.len() > 32 {
            return Err(err(
                raw.name.span(),
                format!("name {name:?} must be 1 to 32 characters of A-Z, a-z, 0-9, '_', '-' (no '.': the run ids are the name, a '.', the condition's name, …)"),
            ));
        }
        if *raw.teachers.get_ref() == 0 {
            return Err(err(
                raw.teachers.span(),
                "teachers must be at least 1".into(),
            ));
        }
        if *raw.replicates.get_ref() == 0 {
            return Err(err(
                raw.replicates.span(),
                "replicates must be at least 1".into(),
            ));
        }
        let mut conditions = Vec::new();
        for c in raw.condition.get_ref() {
            let cname = c.get_ref().name.get_ref().clone();
            if !plain(&cname) || cname.len() > 16 {
                return Err(err(c.get_ref().name.span(), format!("condition name {cname:?} must be 1 to 16 characters of A-Z, a-z, 0-9, '_', '-' (no '.': it is part of the run ids)")));
            }
            if conditions.iter().any(|k: &Condition| k.name == cname) {
                return Err(err(
                    c.get_ref().name.span(),
                    format!("condition {cname:?} appears twice"),
                ));
            }
            let rc = c.get_ref();
            let strategy_line = line_of(text, rc.strategy.span());
            if rc.learner.is_none() {
                if let Some(p) = &rc.learner_params {
                    return Err(err(
                        p.span(),
                        "learner_params needs a learner = \"...\" in the same condition".into(),
                    ));
                }
            }
            let learner = rc.learner.as_ref().map(|l| PluginSpec {
                name: l.get_ref().clone(),
                params: Params::numbers(
                    rc.learner_params
                        .as_ref()
                        .map(|p| p.get_ref().clone())
                        .unwrap_or_default(),
                ),
            });
            conditions.push(Condition {
                name: cname,
                strategy: PluginSpec {
                    name: rc.strategy.get_ref().clone(),
                    params: Params::numbers(
                        rc.params
                            .as_ref()
                            .map(|p| p.get_ref().clone())
                            .unwrap_or_default(),
                    ),
                },
                learner,
                learner_line: rc
                    .learner
                    .as_ref()
                    .map_or_else(|| line_of(text, c.span()), |l| line_of(text, l.span())),
                line: line_of(text, c.span()),
                strategy_line,
                params_line: rc
                    .params
                    .as_ref()
                    .map_or(strategy_line, |p| line_of(text, p.span())),
            });
        }
        if conditions.is_empty() {
            return Err(err(
                raw.condition.span(),
                "an experiment needs at least one [[condition]]".into(),
            ));
        }
        let baseline = match &raw.baseline {
            Some(b) => {
                if !conditions.iter().any(|c| &c.name == b.get_ref()) {
                    return Err(err(
                        b.span(),
                        format!("baseline {:?} is not one of the conditions", b.get_ref()),
                    ));
                }
                b.get_ref().clone()
            }
            None => conditions[0].name.clone(),
        };
        let plugin = |p: &RawPlugin| PluginSpec {
            name: p.name.get_ref().clone(),
            params: Params(p.params.clone()),
        };
        let mut protocol = SessionProtocol::default();
        let mut credit_line = 1;
        if let Some(s) = &raw.session {
            for (field, value) in [
                (&mut protocol.max_training_actions, &s.max_training_actions),
                (&mut protocol.max_test_actions, &s.max_test_actions),
            ] {
                if let Some(v) = value {
                    if *v.get_ref() == 0 {
                        return Err(err(v.span(), "must be at least 1".into()));
                    }
                    *field = *v.get_ref();
                }
            }
            if let Some(w) = &s.wait_ms {
                if *w.get_ref() > 60_000 {
                    return Err(err(w.span(), "wait_ms must be at most 60000".into()));
                }
                protocol.pacing = Pacing::RealTime {
                    wait_ms: *w.get_ref(),
                };
            }
            if let Some(c) = &s.credit {
                credit_line = line_of(text, c.span());
                protocol.credit = PluginSpec {
                    name: c.get_ref().clone(),
                    params: Params::numbers(s.credit_params.clone()),
                };
            }
        }
        let mut population = BTreeMap::new();
        if let Some(t) = &raw.teacher {
            for (k, v) in &t.population {
                let (lo, hi) = *v.get_ref();
                if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                    return Err(err(v.span(), format!("population range {k} = [{lo}, {hi}] must be [low, high] with low <= high")));
                }
                population.insert(k.clone(), (lo, hi));
            }
        }
        let teacher_model = raw
            .teacher
            .as_ref()
            .map_or_else(|| "oracle".into(), |t| t.model.get_ref().clone());
        // A person's reward is about what they saw: the page says which step that was.
        if teacher_model == crate::spec::HUMAN
            && raw.session.as_ref().is_none_or(|s| s.credit.is_none())
        {
            protocol.credit = PluginSpec::named("shown-action");
        }
        let study = match &raw.study {
            Some(st) => Some(study_flow(text, st)?),
            None => None,
        };
        Ok(Experiment {
            study,
            name,
            seed: raw.seed,
            teachers: *raw.teachers.get_ref(),
            replicates: *raw.replicates.get_ref(),
            baseline,
            environment: plugin(&raw.environment),
            learner: raw
                .learner
                .as_ref()
                .map(plugin)
                .unwrap_or_else(|| PluginSpec::named("q-learning")),
            teacher_model,
            population,
            teacher_params: crate::spec::Params(
                raw.teacher
                    .as_ref()
                    .map(|t| t.params.clone())
                    .unwrap_or_default(),
            ),
            protocol,
            conditions,
            lines: Lines {
                environment: line_of(text, raw.environment.name.span()),
                learner: raw
                    .learner
                    .as_ref()
                    .map_or(1, |l| line_of(text, l.name.span())),
                teacher: raw
                    .teacher
                    .as_ref()
                    .map_or(1, |t| line_of(text, t.model.span())),
                credit: credit_line,
            },
        })
    }

    /// The run id of one session: `{experiment}.{condition}.t{teacher}.r{replicate}`.
    pub fn run_id(&self, condition: &str, teacher: u32, replicate: u32) -> crate::ids::RunId {
        crate::ids::RunId::new(format!(
            "{}.{}.t{:03}.r{}",
            self.name, condition, teacher, replicate
        ))
        .expect("names are checked at parse time")
    }

    /// The run id of a participant's session in a study:
    /// `{experiment}.{condition}.p{n}.s{opened}`, with `opened` the time the study was opened
    /// (seconds since 1970): participants are numbered from 0 in each opening, and a study
    /// restarted on the same database never reuses an earlier participant's id.
    pub fn participant_run_id(
        &self,
        condition: &str,
        participant: u32,
        opened: u64,
    ) -> Result<crate::ids::RunId, crate::ids::BadRunId> {
        crate::ids::RunId::new(format!(
            "{}.{}.p{:03}.s{opened}",
            self.name, condition, participant
        ))
    }

    /// The condition, participant number and opening of a participant's run id, as
    /// [`Self::participant_run_id`] makes it (`None` for another shape, or a condition this
    /// experiment does not have).
    pub fn parse_participant_run_id(&self, run: &str) -> Option<(&Condition, u32, u64)> {
        let rest = run.strip_prefix(&self.name)?.strip_prefix('.')?;
        let (rest, opened) = rest.rsplit_once(".s")?;
        let (condition, n) = rest.rsplit_once(".p")?;
        let condition = self.conditions.iter().find(|c| c.name == condition)?;
        Some((condition, n.parse().ok()?, opened.parse().ok()?))
    }

    /// The spec of participant `n`'s session of `condition` in a study opened at `opened`: the
    /// person is the teacher.
    pub fn participant_spec(
        &self,
        condition: &Condition,
        n: u32,
        opened: u64,
    ) -> Result<crate::spec::RunSpec, crate::ids::BadRunId> {
        Ok(self.run_spec(
            self.participant_run_id(&condition.name, n, opened)?,
            condition,
            n,
            0,
            PluginSpec::named(crate::spec::HUMAN),
            &self.plan_hash(&[]),
        ))
    }

    /// The spec of one session of `condition` (which must be one of this experiment's).
    pub fn run_spec(
        &self,
        run: crate::ids::RunId,
        condition: &Condition,
        teacher_index: u32,
        replicate: u32,
        teacher: PluginSpec,
        plan: &str,
    ) -> crate::spec::RunSpec {
        crate::spec::RunSpec {
            run,
            experiment: self.name.clone(),
            condition: condition.name.clone(),
            seed: self.run_seed(teacher_index, replicate),
            teacher_index,
            environment: self.environment.clone(),
            learner: condition
                .learner
                .clone()
                .unwrap_or_else(|| self.learner.clone()),
            strategy: condition.strategy.clone(),
            teacher,
            protocol: self.protocol.clone(),
            plan: plan.to_owned(),
            baseline: self.baseline.clone(),
        }
    }

    /// A fingerprint of what the experiment plays: its name, seed, sizes, plugins and their
    /// parameters, population, protocol and conditions (not the file's comments or layout), and
    /// the simulated teachers drawn for it (`teachers`, empty for people), so that a change of
    /// the default population is a change of plan. 64-bit FNV-1a of their canonical encoding
    /// (bincode, without the wire version), in hex: it tells plans apart; it is no protection
    /// against someone forging one.
    pub fn plan_hash(&self, teachers: &[PluginSpec]) -> String {
        let conditions: Vec<(&str, &PluginSpec, &Option<PluginSpec>)> = self
            .conditions
            .iter()
            .map(|c| (c.name.as_str(), &c.strategy, &c.learner))
            .collect();
        let canonical = crate::codec::encode(&(
            &self.name,
            self.seed,
            self.teachers,
            self.replicates,
            &self.baseline,
            (&self.environment, &self.learner, &self.teacher_model),
            &self.population,
            &self.protocol,
            &conditions,
            teachers,
        ));
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        for b in &canonical[1..] {
            h ^= u64::from(*b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
        format!("{h:016x}")
    }

    /// The seed of one session: the same for every condition, so conditions differ only in
    /// their strategy. 63 bits, so that SQLite stores it as it is.
    pub fn run_seed(&self, teacher: u32, replicate: u32) -> u64 {
        crate::seed::derive(self.seed, &format!("run-{teacher}-{replicate}")) & (i64::MAX as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = r#"
name = "t1"
seed = 7
teachers = 3
baseline = "base"

[environment]
name = "kitchen"

[teacher.population]
positive_bias = [0.4, 0.6]

[session]
max_training_actions = 500

[[condition]]
name = "base"
strategy = "symmetric"

[[condition]]
name = "undo"
strategy = "undo"
params = { threshold = -0.25 }
"#;

    #[test]
    fn the_plan_hash_follows_what_is_played_not_how_the_file_is_written() {
        let e = Experiment::parse(GOOD).unwrap();
        let commented = Experiment::parse(&format!("# a note\n\n{GOOD}")).unwrap();
        assert_eq!(e.plan_hash(&[]), commented.plan_hash(&[]));
        assert_eq!(e.plan_hash(&[]).len(), 16);
        let mut other = e.clone();
        other.seed += 1;
        assert_ne!(e.plan_hash(&[]), other.plan_hash(&[]));
        let mut fewer = e.clone();
        fewer.teachers -= 1;
        assert_ne!(e.plan_hash(&[]), fewer.plan_hash(&[]));
        // Other teachers drawn (a changed default population) are another plan.
        let a = [PluginSpec::named("oracle").with("positive_bias", 0.5)];
        let b = [PluginSpec::named("oracle").with("positive_bias", 0.6)];
        assert_ne!(e.plan_hash(&a), e.plan_hash(&b));
        assert_eq!(e.plan_hash(&a), commented.plan_hash(&a));
    }

    #[test]
    fn parses_a_good_file() {
        let e = Experiment::parse(GOOD).unwrap();
        assert_eq!(e.conditions.len(), 2);
        assert_eq!(
            e.conditions[1].strategy.params.number("threshold"),
            Some(-0.25)
        );
        assert_eq!(e.protocol.max_training_actions, 500);
        assert_eq!(e.population["positive_bias"], (0.4, 0.6));
        assert_eq!(e.conditions[1].line, 20);
        assert_eq!(e.run_id("undo", 2, 0).as_str(), "t1.undo.t002.r0");
    }

    fn error(text: &str) -> ExperimentError {
        Experiment::parse(text).unwrap_err()
    }

    /// Run ids are `{experiment}.{condition}.…`: with a dot in a name, `a.b` + `undo` and `a` +
    /// `b.undo` would name the same runs. A dot is refused in both, with the line.
    #[test]
    fn a_dot_in_an_experiment_or_condition_name_is_refused() {
        let e = error(&GOOD.replace("name = \"t1\"", "name = \"t1.b\""));
        assert_eq!(e.line, 2, "{e}");
        assert!(e.reason.contains("no '.'"), "{e}");
        let e = error(&GOOD.replace("name = \"undo\"", "name = \"b.undo\""));
        assert_eq!(e.line, 21, "{e}");
        assert!(e.reason.contains("no '.'"), "{e}");
    }

    #[test]
    fn mistakes_are_refused_with_their_line() {
        let e = error(&GOOD.replace("teachers = 3", "teachers = \"three\""));
        assert_eq!(e.line, 4, "{e}");
        let e = error(&GOOD.replace("max_training_actions", "max_trainig_actions"));
        assert_eq!(e.line, 14, "{e}");
        assert!(e.reason.contains("max_trainig_actions"), "{e}");
        let e = error(&GOOD.replace("[0.4, 0.6]", "[0.6, 0.4]"));
        assert_eq!(e.line, 11, "{e}");
        let e = error(&GOOD.replace("baseline = \"base\"", "baseline = \"nope\""));
        assert_eq!(e.line, 5, "{e}");
        let e = error(&GOOD.replace("name = \"undo\"", "name = \"base\""));
        assert_eq!(e.line, 21, "{e}");
        assert!(e.reason.contains("twice"), "{e}");
        let e = error(&GOOD.replace("teachers = 3", "teachers = 0"));
        assert_eq!(e.line, 4, "{e}");
        let e = error("name = \"x\"\nseed = 1\nteachers = 1\n[environment]\nname = \"kitchen\"\n");
        assert!(e.reason.contains("condition"), "{e}");
    }

    #[test]
    fn a_participants_run_id_reads_back() {
        let e = Experiment::parse(GOOD).unwrap();
        let id = e.participant_run_id("undo", 12, 1_797_000_000).unwrap();
        let (c, n, opened) = e.parse_participant_run_id(id.as_str()).unwrap();
        assert_eq!((c.name.as_str(), n, opened), ("undo", 12, 1_797_000_000));
        assert!(e.parse_participant_run_id("t1.undo.t002.r0").is_none());
        assert!(e.parse_participant_run_id("t1.other.p001.s5").is_none());
    }

    #[test]
    fn a_study_flow_is_read_and_its_mistakes_named_with_their_line() {
        let study = "\n[study]\nconsent = \"consent.txt\"\ntime_limit_minutes = 20\ncompletion_code = \"ABC\"\n\n[[study.question]]\nid = \"clarity\"\ntext = \"How clear?\"\nscale = [1, 7]\n";
        let text = GOOD.replace("[session]", &format!("{study}\n[session]"));
        let e = Experiment::parse(&text).unwrap();
        let s = e.study.unwrap();
        assert_eq!(
            (s.consent.file.as_str(), s.consent.line),
            ("consent.txt", 15)
        );
        assert_eq!(s.time_limit_s, Some(1200));
        assert_eq!(s.participant_param, "participant");
        assert!(matches!(
            s.questions[0].answer,
            AnswerKind::Scale {
                low: 1,
                high: 7,
                ..
            }
        ));
        // A human study with no credit rule named credits the action shown.
        let human = GOOD.replace(
            "[environment]",
            "[teacher]\nmodel = \"human\"\n\n[environment]",
        );
        assert_eq!(
            Experiment::parse(&human).unwrap().protocol.credit.name,
            "shown-action"
        );
        assert_eq!(
            Experiment::parse(GOOD).unwrap().protocol.credit.name,
            "last-action"
        );
        let e = error(&text.replace("consent = \"consent.txt\"\n", ""));
        assert!(e.reason.contains("consent"), "{e}");
        let e = error(&text.replace("scale = [1, 7]", "scale = [7, 1]"));
        assert_eq!(e.line, 22, "{e}");
        let e = error(&text.replace("scale = [1, 7]", "scale = [1, 7]\nchoices = [\"a\", \"b\"]"));
        assert!(e.reason.contains("both a scale and choices"), "{e}");
        let e = error(&text.replace("time_limit_minutes = 20", "time_limit_minutes = -3"));
        assert_eq!(e.line, 16, "{e}");
        let e = error(&text.replace("id = \"clarity\"", "id = \"how clear\""));
        assert_eq!(e.line, 20, "{e}");
    }
}

/// What the deployment's shipped files hold in place of what a lab must choose itself
/// (passwords in `deploy/zenoh/`, the consent text and the completion code of
/// `deploy/experiments/study.toml`), compared without case: `tutelage router` and `tutelage
/// study` refuse a file that still holds it (`study --demo` runs anyway, saying so).
pub const PLACEHOLDER: &str = "change-me";

/// Whether `text` still holds the shipped [`PLACEHOLDER`].
pub fn is_placeholder(text: &str) -> bool {
    text.to_ascii_lowercase().contains(PLACEHOLDER)
}
