//! `tutelage grant`: lets one remote teacher into one run through the router, without a
//! hand-edited configuration.
//!
//! The router's access control (`deploy/zenoh/router.json5`) gives a remote teacher four rules
//! (its run's feedback in, word of that key's subscribers out, the subscription to its run's
//! observations in, the observations out), a subject and a policy. The shipped file has them
//! once, for the template user `teacher-p000`; this command copies them for a new user and run,
//! next to the template (so the file keeps its comments and its order), adds the user with a
//! password of its own to the router's credentials file, and writes the teacher's client
//! configuration. Every file it writes holds a password and is written mode 600; the router
//! reads them when it starts.

use super::Execute;
use anyhow::{bail, Context, Result};
use rand::Rng;
use std::path::{Path, PathBuf};
use tutelage_schemas::keys;
use tutelage_schemas::RunId;

/// The user whose rules are the template.
const TEMPLATE: &str = "teacher-p000";

/// Let a remote teacher into one run: a user of their own, allowed that run's feedback and
/// observations only, in the router's configuration and credentials, and the teacher's client
/// configuration. Restart the router afterwards.
#[derive(clap::Args)]
pub struct Grant {
    /// The run the teacher may teach (as `tutelage experiment` prints it).
    #[arg(long)]
    run: String,
    /// The teacher's user name (letters, digits and dashes), new to the router.
    #[arg(long)]
    user: String,
    /// The router's configuration, changed in place.
    #[arg(long)]
    config: PathBuf,
    /// Where to write the teacher's client configuration (default `USER.json5`).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// `conf` with the template's four rules, its policy and its subject copied for `user` and
/// `run`, each copy right after its original.
pub fn with_teacher(conf: &str, user: &str, run: &str) -> Result<String> {
    let missing = || {
        anyhow::anyhow!(
            "the router's configuration has no rules of the template teacher `{TEMPLATE}` to \
             copy (the shipped deploy/zenoh/router.json5 has them)"
        )
    };
    if conf.contains(&format!("usernames: [\"{user}\"]")) {
        bail!("the router's configuration already has a user `{user}`: choose another name");
    }
    let first = conf
        .find(&format!("id: \"{TEMPLATE}-feedback\""))
        .ok_or_else(missing)?;
    let rules_start = conf[..first].rfind("      {").ok_or_else(missing)?;
    let last = conf
        .find(&format!("id: \"{TEMPLATE}-observations\""))
        .ok_or_else(missing)?;
    let rules_end =
        last + conf[last..].find("      },\n").ok_or_else(missing)? + "      },\n".len();
    let rules = &conf[rules_start..rules_end];
    // The template's run, from its feedback rule's key (taken apart by the schemas' keys).
    let key_at = rules.find("key_exprs: [\"").ok_or_else(missing)? + "key_exprs: [\"".len();
    let key = &rules[key_at..key_at + rules[key_at..].find('"').ok_or_else(missing)?];
    let template_run = keys::parse_run_key(key).ok_or_else(missing)?.run;
    let template_run = RunId::new(template_run).map_err(|_| missing())?;
    let run = RunId::new(run)?;
    let policy_at = conf
        .find(&format!("rules: [\"{TEMPLATE}-feedback\""))
        .ok_or_else(missing)?;
    let policy_start = conf[..policy_at].rfind("      {").ok_or_else(missing)?;
    let policy_end =
        policy_at + conf[policy_at..].find("      },\n").ok_or_else(missing)? + "      },\n".len();
    let subject = format!("      {{ id: \"{TEMPLATE}\", usernames: [\"{TEMPLATE}\"] }},\n");
    let subject_at = conf.find(&subject).ok_or_else(missing)?;
    let copy = |s: &str| {
        s.replace(TEMPLATE, user)
            .replace(&keys::run_prefix(&template_run), &keys::run_prefix(&run))
    };
    // The three places, from the last to the first, so that each offset still holds.
    let mut out = conf.to_owned();
    let mut at = [
        (policy_end, copy(&conf[policy_start..policy_end])),
        (subject_at + subject.len(), copy(&subject)),
        (rules_end, copy(rules)),
    ];
    at.sort_by_key(|(i, _)| std::cmp::Reverse(*i));
    for (i, text) in at {
        out.insert_str(i, &text);
    }
    Ok(out)
}

/// The teacher's client configuration.
fn client_config(user: &str, password: &str, run: &str) -> String {
    format!(
        "// What the remote teacher `{user}` uses to join the router (written by `tutelage grant`):\n\
         // it may publish run {run}'s feedback and read its observations, nothing else.\n\
         //   tutelage teach --run {run} --client --connect tcp/ROUTER:7447 --zenoh-config THIS-FILE\n\
         {{\n  mode: \"client\",\n  scouting: {{ multicast: {{ enabled: false }} }},\n  \
         transport: {{ auth: {{ usrpwd: {{ user: \"{user}\", password: \"{password}\" }} }} }},\n}}\n"
    )
}

/// The credentials file a router configuration names (relative to where the router starts).
fn credentials_of(conf: &str) -> Option<PathBuf> {
    let at = conf.find("dictionary_file")?;
    conf[at..].split('"').nth(1).map(PathBuf::from)
}

/// Writes `text` to `path` with mode 600, through a file beside it renamed into place.
fn write_private(path: &Path, text: &str) -> Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let tmp = path.with_extension("grant-tmp");
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(0o600)
        .open(&tmp)
        .with_context(|| format!("writing {}", tmp.display()))?;
    f.write_all(text.as_bytes())
        .and_then(|()| f.sync_all())
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
}

impl Execute for Grant {
    fn execute(self) -> Result<()> {
        let run = RunId::new(&self.run).map_err(|e| anyhow::anyhow!("--run: {e}"))?;
        let user = &self.user;
        if user.is_empty() || !user.chars().all(|c| c.is_ascii_alphanumeric() || c == '-') {
            bail!("--user {user:?}: a user name is letters, digits and dashes");
        }
        let conf = std::fs::read_to_string(&self.config).with_context(|| {
            format!(
                "reading the router's configuration {}",
                self.config.display()
            )
        })?;
        tutelage_bus::private(&self.config)?;
        let changed = with_teacher(&conf, user, run.as_str())?;
        let credentials = credentials_of(&conf).with_context(|| {
            format!(
                "{} names no credentials file (dictionary_file)",
                self.config.display()
            )
        })?;
        let mut secrets = std::fs::read_to_string(&credentials)
            .with_context(|| format!("reading the credentials file {}", credentials.display()))?;
        tutelage_bus::private(&credentials)?;
        if secrets
            .lines()
            .any(|l| l.split(':').next() == Some(user.as_str()))
        {
            bail!("{} already has a user `{user}`", credentials.display());
        }
        let out = self
            .out
            .unwrap_or_else(|| PathBuf::from(format!("{user}.json5")));
        if out.exists() {
            bail!("{} exists: choose another --out", out.display());
        }
        let password: String = rand::thread_rng()
            .sample_iter(rand::distributions::Alphanumeric)
            .take(24)
            .map(char::from)
            .collect();
        if !secrets.is_empty() && !secrets.ends_with('\n') {
            secrets.push('\n');
        }
        secrets.push_str(&format!("{user}:{password}\n"));
        // The teacher's file first: if anything after it fails, the router is unchanged.
        write_private(&out, &client_config(user, &password, run.as_str()))?;
        write_private(&credentials, &secrets)?;
        write_private(&self.config, &changed)?;
        eprintln!(
            "tutelage: {user} may now teach run {run} through the router (its rules in {}, its \
             password in {}); restart the router, then give the teacher {} (it holds the \
             password) to run:\n  tutelage teach --run {run} --client --connect tcp/ROUTER:7447 \
             --zenoh-config {}",
            self.config.display(),
            credentials.display(),
            out.display(),
            out.display()
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tutelage_schemas::keys::Topic;

    const SHIPPED: &str = include_str!("../../../../deploy/zenoh/router.json5");

    #[test]
    fn a_grant_copies_the_templates_rules_policy_and_subject_for_the_user_and_run() {
        let out = with_teacher(SHIPPED, "teacher-ada", "table1.undo.t003.r0").unwrap();
        for id in ["feedback", "feedback-heard", "observe", "observations"] {
            assert_eq!(
                out.matches(&format!("id: \"teacher-ada-{id}\"")).count(),
                1,
                "{id}"
            );
            // The template stays as it was.
            assert_eq!(out.matches(&format!("id: \"{TEMPLATE}-{id}\"")).count(), 1);
        }
        assert!(out.contains("{ id: \"teacher-ada\", usernames: [\"teacher-ada\"] }"));
        assert!(out.contains("\"teacher-ada-feedback\", \"teacher-ada-feedback-heard\""));
        let run = RunId::new("table1.undo.t003.r0").unwrap();
        let person = keys::run(&run, Topic::Person);
        assert_eq!(out.matches(person.as_str()).count(), 2, "{person}");
        let obs = keys::run(&run, Topic::Obs);
        assert_eq!(out.matches(obs.as_str()).count(), 2, "{obs}");
        // Nothing of the file was changed or lost: its lines are all there, in their order.
        let mut shipped = SHIPPED.lines().peekable();
        for line in out.lines() {
            if shipped.peek() == Some(&line) {
                shipped.next();
            }
        }
        assert_eq!(
            shipped.next(),
            None,
            "a line of the shipped file is missing"
        );
        // Twice the same user is refused, and so is a file with no template.
        assert!(with_teacher(&out, "teacher-ada", "x.y.t0.r0")
            .unwrap_err()
            .to_string()
            .contains("already has a user"));
        assert!(with_teacher("{}", "teacher-ada", "x.y.t0.r0")
            .unwrap_err()
            .to_string()
            .contains("no rules of the template"));
        // A second grant beside the first.
        let two = with_teacher(&out, "teacher-bob", "table1.undo.t004.r0").unwrap();
        assert!(
            two.contains("id: \"teacher-bob-observations\"")
                && two.contains("id: \"teacher-ada-observations\"")
        );
    }
}
