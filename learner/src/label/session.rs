//! A labelling session: the pairs that may be asked (the pool), every answer in the order it was given
//! (a label or a skip, who gave it, when), and the pair each annotator is shown now. It is saved as
//! `<out stem>.session.json` beside the preference file after every answer, and the preference file
//! of the labels so far is written from it; a restart reads the session back and goes on where it
//! stopped.
//!
//! Annotators are kept apart: a pair shown to one is not shown to another until it is answered, a
//! skip takes a pair away from the one who skipped it only, and undo takes back the undoer's own last
//! answer and shows that pair again.

use std::collections::HashMap;

use prc_common::data::prefs::{FORMAT_VERSION, Label, PreferenceSet};
use serde::{Deserialize, Serialize};

/// The session file's own version.
const SESSION_VERSION: u32 = 1;

/// One pair of clips that may be asked: their starts and their common length.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Query {
    pub first: u32,
    pub second: u32,
    pub len: u32,
}

/// An annotator's answer to a pair.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Choice {
    First,
    Second,
    Equal,
    Skip,
}

impl Choice {
    pub fn parse(s: &str) -> Option<Choice> {
        match s {
            "first" => Some(Choice::First),
            "second" => Some(Choice::Second),
            "equal" => Some(Choice::Equal),
            "skip" => Some(Choice::Skip),
            _ => None,
        }
    }

    /// The Bradley–Terry target of a label (None for a skip).
    pub fn target(self) -> Option<f32> {
        self.label().map(Label::target)
    }

    fn label(self) -> Option<Label> {
        match self {
            Choice::First => Some(Label::First),
            Choice::Second => Some(Label::Second),
            Choice::Equal => Some(Label::Equal),
            Choice::Skip => None,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Answer {
    /// Index into the pool.
    pub query: usize,
    pub annotator: String,
    pub choice: Choice,
    /// RFC 3339, UTC.
    pub at: String,
}

/// How the next pair is chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum QueryRule {
    /// The pool's own (random) order.
    Uniform,
    /// The open pair on which an ensemble of reward models fitted to the labels so far disagrees
    /// most (the pool's order until the first fit).
    Disagreement,
}

/// What a session is of: a restart with other settings is refused rather than mixed in.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Identity {
    pub dataset_hash: String,
    pub dataset_len: usize,
    pub rule: QueryRule,
    /// Labels wanted.
    pub target: usize,
    pub pool: Vec<Query>,
}

#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SessionFile {
    session_version: u32,
    #[serde(flatten)]
    identity: Identity,
    answers: Vec<Answer>,
}

/// Why an answer or an undo was not taken.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum AnswerError {
    #[error("pair {query} is not the pair shown to {annotator} (shown: {shown})")]
    NotShown {
        query: usize,
        annotator: String,
        shown: String,
    },
    #[error("{0} has no answer to undo")]
    NothingToUndo(String),
}

pub struct Session {
    pub identity: Identity,
    answers: Vec<Answer>,
    /// The pair each annotator is shown now.
    shown: HashMap<String, usize>,
}

impl Session {
    pub fn new(identity: Identity) -> Session {
        Session {
            identity,
            answers: vec![],
            shown: HashMap::new(),
        }
    }

    /// A saved session (the text of its file), checked to be of `identity`; the error names each
    /// setting that differs.
    pub fn resume(text: &str, identity: Identity) -> Result<Session, String> {
        let file: SessionFile =
            serde_json::from_str(text).map_err(|e| format!("not a label session: {e}"))?;
        if file.session_version != SESSION_VERSION {
            return Err(format!(
                "session_version {}: this prc reads version {SESSION_VERSION}",
                file.session_version
            ));
        }
        let (a, b) = (&file.identity, &identity);
        let mut differ = vec![];
        if (&a.dataset_hash, a.dataset_len) != (&b.dataset_hash, b.dataset_len) {
            differ.push(format!(
                "dataset (session: hash {}, {} transitions; now {}, {})",
                a.dataset_hash, a.dataset_len, b.dataset_hash, b.dataset_len
            ));
        }
        if a.rule != b.rule {
            differ.push(format!("--query (session: {:?}; now {:?})", a.rule, b.rule));
        }
        if a.target != b.target {
            differ.push(format!(
                "labels wanted (session: {}; now {})",
                a.target, b.target
            ));
        }
        if a.pool != b.pool {
            differ.push(
                "the pairs to ask (--pairs, --queries, --clip-len, --seed or --pool-factor)".into(),
            );
        }
        if !differ.is_empty() {
            return Err(format!(
                "made with other settings: {}; start it again with its settings or choose another --out",
                differ.join(", ")
            ));
        }
        if let Some((i, a)) = file
            .answers
            .iter()
            .enumerate()
            .find(|(_, a)| a.query >= identity.pool.len())
        {
            return Err(format!(
                "answer {i} is to pair {} of a pool of {}",
                a.query,
                identity.pool.len()
            ));
        }
        Ok(Session {
            identity,
            answers: file.answers,
            shown: HashMap::new(),
        })
    }

    /// The session file's text.
    pub fn to_json(&self) -> String {
        let file = SessionFile {
            session_version: SESSION_VERSION,
            identity: self.identity.clone(),
            answers: self.answers.clone(),
        };
        serde_json::to_string_pretty(&file).expect("a session serialises")
    }

    pub fn answers(&self) -> &[Answer] {
        &self.answers
    }

    /// Labels given (skips aside), by everyone.
    pub fn labelled(&self) -> usize {
        self.answers
            .iter()
            .filter(|a| a.choice != Choice::Skip)
            .count()
    }

    /// Labels given by `annotator`.
    pub fn labelled_by(&self, annotator: &str) -> usize {
        self.answers
            .iter()
            .filter(|a| a.choice != Choice::Skip && a.annotator == annotator)
            .count()
    }

    pub fn done(&self) -> bool {
        self.labelled() >= self.identity.target
    }

    /// Whether `annotator` has an answer to undo.
    pub fn can_undo(&self, annotator: &str) -> bool {
        self.answers.iter().any(|a| a.annotator == annotator)
    }

    /// The pair `annotator` is to answer: the one shown to them, else the open pair (no label yet,
    /// not skipped by them, not shown to another) that `score` ranks highest (ties and no scores: the
    /// pool's order). None when the session has its labels or nothing is left for them.
    pub fn next_for(&mut self, annotator: &str, score: Option<&[f64]>) -> Option<usize> {
        if let Some(&q) = self.shown.get(annotator) {
            return Some(q);
        }
        if self.done() {
            return None;
        }
        let mut closed = vec![false; self.identity.pool.len()];
        for a in &self.answers {
            if a.choice != Choice::Skip || a.annotator == annotator {
                closed[a.query] = true;
            }
        }
        for &q in self.shown.values() {
            closed[q] = true;
        }
        let open = (0..closed.len()).filter(|&q| !closed[q]);
        let pick = match score {
            // The first of the highest scores: `max_by` keeps the last of equals, so walk backwards.
            Some(s) => open.rev().max_by(|&a, &b| s[a].total_cmp(&s[b])),
            None => open.min(),
        }?;
        self.shown.insert(annotator.to_string(), pick);
        Some(pick)
    }

    /// Takes `annotator`'s answer to `query`, which must be the pair shown to them.
    pub fn answer(
        &mut self,
        annotator: &str,
        query: usize,
        choice: Choice,
        at: String,
    ) -> Result<(), AnswerError> {
        let shown = self.shown.get(annotator).copied();
        if shown != Some(query) {
            return Err(AnswerError::NotShown {
                query,
                annotator: annotator.to_string(),
                shown: shown.map_or("none".into(), |q| q.to_string()),
            });
        }
        self.shown.remove(annotator);
        self.answers.push(Answer {
            query,
            annotator: annotator.to_string(),
            choice,
            at,
        });
        Ok(())
    }

    /// Takes back `annotator`'s last answer and shows its pair to them again; returns the pair.
    pub fn undo(&mut self, annotator: &str) -> Result<usize, AnswerError> {
        let i = self
            .answers
            .iter()
            .rposition(|a| a.annotator == annotator)
            .ok_or_else(|| AnswerError::NothingToUndo(annotator.to_string()))?;
        let query = self.answers.remove(i).query;
        self.shown.insert(annotator.to_string(), query);
        Ok(query)
    }

    /// The labels so far as a preference file (version 2: per-pair clip lengths where they differ,
    /// annotators, times); None before the first label.
    pub fn preference_set(&self) -> Option<PreferenceSet> {
        let labelled: Vec<(&Answer, Label)> = self
            .answers
            .iter()
            .filter_map(|a| Some((a, a.choice.label()?)))
            .collect();
        let first = labelled.first()?;
        let pool = &self.identity.pool;
        let clip_len = pool[first.0.query].len as usize;
        let lens: Vec<u32> = labelled.iter().map(|(a, _)| pool[a.query].len).collect();
        Some(PreferenceSet {
            format_version: FORMAT_VERSION,
            dataset_hash: self.identity.dataset_hash.clone(),
            dataset_len: self.identity.dataset_len,
            clip_len,
            clip_lens: lens.iter().any(|&l| l as usize != clip_len).then_some(lens),
            pairs: labelled
                .iter()
                .map(|(a, _)| (pool[a.query].first, pool[a.query].second))
                .collect(),
            labels: labelled.iter().map(|&(_, l)| l).collect(),
            probabilities: None,
            annotators: Some(labelled.iter().map(|(a, _)| a.annotator.clone()).collect()),
            labelled_at: Some(labelled.iter().map(|(a, _)| a.at.clone()).collect()),
            source: Some("prc-learner label serve".into()),
            mode: None,
            scale: None,
            seed: None,
        })
    }
}

/// An annotator id as a URL carries it: 1 to 64 of letters, digits, `-`, `_`, `.`.
pub fn valid_annotator(id: &str) -> bool {
    (1..=64).contains(&id.len())
        && id
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"-_.".contains(&b))
}

/// `t` as RFC 3339 in UTC to the second (`2026-12-21T23:25:15Z`).
pub fn rfc3339_utc(t: std::time::SystemTime) -> String {
    let secs = t
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs()) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + (month <= 2) as i64;
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn identity(pool: usize, target: usize) -> Identity {
        Identity {
            dataset_hash: "h".into(),
            dataset_len: 1000,
            rule: QueryRule::Uniform,
            target,
            pool: (0..pool as u32)
                .map(|i| Query {
                    first: 10 * i,
                    second: 10 * i + 500,
                    len: 20,
                })
                .collect(),
        }
    }

    fn at() -> String {
        "2026-12-21T00:00:00Z".into()
    }

    #[test]
    fn two_annotators_are_shown_different_pairs_and_skips_are_their_own() {
        let mut s = Session::new(identity(4, 4));
        assert_eq!(s.next_for("alice", None), Some(0));
        // Asking again shows the same pair; bob gets the next one.
        assert_eq!(s.next_for("alice", None), Some(0));
        assert_eq!(s.next_for("bob", None), Some(1));
        s.answer("alice", 0, Choice::Skip, at()).unwrap();
        // Alice skipped 0 and bob holds 1: she gets 2; once bob moves on, 0 is open to him.
        assert_eq!(s.next_for("alice", None), Some(2));
        s.answer("bob", 1, Choice::First, at()).unwrap();
        assert_eq!(s.next_for("bob", None), Some(0));
        assert_eq!(
            s.answer("alice", 0, Choice::Second, at()),
            Err(AnswerError::NotShown {
                query: 0,
                annotator: "alice".into(),
                shown: "2".into()
            })
        );
        assert_eq!(
            (s.labelled(), s.labelled_by("bob"), s.labelled_by("alice")),
            (1, 1, 0)
        );
    }

    #[test]
    fn undo_takes_back_the_undoers_last_answer_and_shows_its_pair_again() {
        let mut s = Session::new(identity(5, 5));
        for (who, choice) in [("alice", Choice::First), ("bob", Choice::Equal)] {
            let q = s.next_for(who, None).unwrap();
            s.answer(who, q, choice, at()).unwrap();
        }
        assert_eq!(s.next_for("alice", None), Some(2));
        // Alice's last answer was to pair 0 (bob's to 1 stays).
        assert_eq!(s.undo("alice"), Ok(0));
        assert_eq!(s.next_for("alice", None), Some(0));
        // The pair she was shown before the undo is open again.
        assert_eq!(s.next_for("bob", None), Some(2));
        assert_eq!(
            s.undo("carol"),
            Err(AnswerError::NothingToUndo("carol".into()))
        );
        s.answer("alice", 0, Choice::Second, at()).unwrap();
        let set = s.preference_set().unwrap();
        assert_eq!(set.pairs, vec![(10, 510), (0, 500)]);
        assert_eq!(set.labels, vec![Label::Equal, Label::Second]);
        assert_eq!(
            set.annotators,
            Some(vec!["bob".to_string(), "alice".to_string()])
        );
        assert_eq!(set.clip_lens, None);
        set.validate().unwrap();
    }

    #[test]
    fn the_highest_score_is_asked_first_and_the_session_ends_at_its_target() {
        let mut s = Session::new(identity(4, 2));
        let score = [0.1, 0.9, 0.9, 0.3];
        assert_eq!(s.next_for("a", Some(&score)), Some(1));
        s.answer("a", 1, Choice::First, at()).unwrap();
        assert_eq!(s.next_for("a", Some(&score)), Some(2));
        s.answer("a", 2, Choice::Skip, at()).unwrap();
        assert_eq!(s.next_for("a", Some(&score)), Some(3));
        s.answer("a", 3, Choice::Second, at()).unwrap();
        assert!(s.done());
        assert_eq!(s.next_for("a", Some(&score)), None);
    }

    #[test]
    fn a_saved_session_resumes_and_refuses_other_settings() {
        let mut s = Session::new(identity(3, 3));
        let q = s.next_for("a", None).unwrap();
        s.answer("a", q, Choice::Equal, at()).unwrap();
        let text = s.to_json();
        let r = Session::resume(&text, identity(3, 3)).unwrap();
        assert_eq!(r.answers(), s.answers());
        let e = Session::resume(&text, identity(4, 2)).err().unwrap();
        assert!(e.contains("labels wanted (session: 3; now 2)"), "{e}");
        assert!(e.contains("the pairs to ask"), "{e}");
        let e = Session::resume("{}", identity(3, 3)).err().unwrap();
        assert!(e.starts_with("not a label session"), "{e}");
    }

    #[test]
    fn annotator_ids_and_times() {
        assert!(valid_annotator("alice.b-2_x"));
        assert!(!valid_annotator(""));
        assert!(!valid_annotator("a/b"));
        assert!(!valid_annotator(&"a".repeat(65)));
        let t = std::time::UNIX_EPOCH + std::time::Duration::from_secs(1_798_155_915);
        assert_eq!(rfc3339_utc(t), "2026-12-24T23:45:15Z");
        let leap = std::time::UNIX_EPOCH + std::time::Duration::from_secs(951_782_400);
        assert_eq!(rfc3339_utc(leap), "2000-02-29T00:00:00Z");
    }
}
