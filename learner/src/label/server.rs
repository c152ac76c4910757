//! The labelling page's HTTP routes. Every request must carry the server's token (`?token=` or an
//! `X-Prc-Token` header); the only paths are the page, three API calls and the clips of the pool's
//! pairs, each rendered in memory (no request path ever reaches the file system).
//!
//! - `GET /` the page;
//! - `GET /api/state?annotator=ID` the pair shown to ID (chosen now if none is), the progress and the
//!   clips' learned returns;
//! - `POST /api/answer?annotator=ID` with `{"query": N, "choice": "first"|"second"|"equal"|"skip"}`;
//! - `POST /api/undo?annotator=ID` takes back ID's last answer;
//! - `GET /clip/N/0.gif`, `/clip/N/1.gif` the first and second clip of pair N.

use std::collections::HashMap;
use std::io::Read;

use serde::Deserialize;
use serde_json::{Value, json};
use tiny_http::{Header, Method, Request, Response};

use super::Labeller;
use super::session::{Choice, QueryRule, rfc3339_utc, valid_annotator};

/// Largest request body taken (an answer is a few dozen bytes).
const MAX_BODY: u64 = 4096;

struct Reply {
    status: u16,
    content_type: &'static str,
    body: Vec<u8>,
}

impl Reply {
    fn json(status: u16, v: Value) -> Reply {
        Reply {
            status,
            content_type: "application/json",
            body: serde_json::to_vec(&v).expect("JSON serialises"),
        }
    }

    fn error(status: u16, message: impl Into<String>) -> Reply {
        Reply::json(status, json!({ "error": message.into() }))
    }
}

/// Answers one request (a client that went away is no error of the server's).
pub fn respond(l: &mut Labeller, mut request: Request) {
    let reply = route(l, &mut request);
    let mut response = Response::from_data(reply.body)
        .with_status_code(reply.status)
        .with_header(header("Content-Type", reply.content_type))
        .with_header(header("X-Content-Type-Options", "nosniff"))
        .with_header(header("Referrer-Policy", "no-referrer"));
    if reply.content_type.starts_with("text/html") {
        // The page is self-contained: nothing is loaded from anywhere but this server.
        response.add_header(header(
            "Content-Security-Policy",
            "default-src 'none'; img-src 'self'; connect-src 'self'; script-src 'unsafe-inline'; style-src 'unsafe-inline'",
        ));
    }
    if reply.content_type != "image/gif" {
        response.add_header(header("Cache-Control", "no-store"));
    }
    let _ = request.respond(response);
}

fn header(name: &str, value: &str) -> Header {
    Header::from_bytes(name.as_bytes(), value.as_bytes()).expect("a valid header")
}

fn params(query: &str) -> HashMap<&str, &str> {
    query
        .split('&')
        .filter_map(|kv| kv.split_once('='))
        .collect()
}

/// Equal without an early exit on the first differing byte.
fn same_token(given: &str, token: &str) -> bool {
    given.len() == token.len()
        && given
            .bytes()
            .zip(token.bytes())
            .fold(0u8, |acc, (a, b)| acc | (a ^ b))
            == 0
}

fn route(l: &mut Labeller, request: &mut Request) -> Reply {
    let url = request.url().to_string();
    let (path, query) = url.split_once('?').unwrap_or((&url, ""));
    let params = params(query);
    let header_token = request
        .headers()
        .iter()
        .find(|h| h.field.equiv("X-Prc-Token"))
        .map(|h| h.value.as_str().to_string());
    let given = params
        .get("token")
        .map(|t| t.to_string())
        .or(header_token)
        .unwrap_or_default();
    if !same_token(&given, &l.token) {
        return Reply::error(
            403,
            "this request lacks the server's token (open the URL that label serve printed)",
        );
    }
    let annotator = || -> Result<&str, Reply> {
        match params.get("annotator") {
            Some(a) if valid_annotator(a) => Ok(a),
            Some(a) => Err(Reply::error(
                400,
                format!("annotator \"{a}\": expected 1 to 64 letters, digits, '-', '_' or '.'"),
            )),
            None => Err(Reply::error(
                400,
                "no annotator: add &annotator=NAME to the URL",
            )),
        }
    };
    let method = request.method().clone();
    let result = match (&method, path) {
        (Method::Get, "/") => Ok(Reply {
            status: 200,
            content_type: "text/html; charset=utf-8",
            body: super::page::PAGE.as_bytes().to_vec(),
        }),
        (Method::Get, "/api/state") => annotator().map(|a| Reply::json(200, l.state(a))),
        (Method::Post, "/api/answer") => {
            annotator().and_then(|a| read_body(request).and_then(|body| l.answer(a, &body)))
        }
        (Method::Post, "/api/undo") => annotator().and_then(|a| l.undo(a)),
        (Method::Get, p) if p.starts_with("/clip/") => l.clip(&p["/clip/".len()..]),
        _ => Err(Reply::error(
            404,
            format!("{} {path}: no such page", method),
        )),
    };
    result.unwrap_or_else(|e| e)
}

fn read_body(request: &mut Request) -> Result<Vec<u8>, Reply> {
    let mut body = vec![];
    request
        .as_reader()
        .take(MAX_BODY + 1)
        .read_to_end(&mut body)
        .map_err(|e| Reply::error(400, format!("the request body: {e}")))?;
    if body.len() as u64 > MAX_BODY {
        return Err(Reply::error(
            413,
            format!("a body of more than {MAX_BODY} bytes"),
        ));
    }
    Ok(body)
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct AnswerBody {
    query: usize,
    choice: String,
}

impl Labeller {
    /// What the page shows `annotator`.
    fn state(&mut self, annotator: &str) -> Value {
        let order = match (&self.ensemble, self.session.identity.rule) {
            (Some(e), QueryRule::Disagreement) => Some(e.disagreement.as_slice()),
            _ => None,
        };
        let q = self.session.next_for(annotator, order);
        let (returns, returns_from) = match (&self.model_returns, &self.ensemble, q) {
            (Some((path, r)), _, Some(q)) => {
                (Some(r[q]), Some(format!("reward model {}", path.display())))
            }
            (None, Some(e), Some(q)) => (
                Some(e.returns[q]),
                Some(format!(
                    "mean of {} reward models fitted to {} labels",
                    self.members, e.labels
                )),
            ),
            _ => (None, None),
        };
        let disagreement = match (&self.ensemble, q) {
            (Some(e), Some(q)) => Some(e.disagreement[q]),
            _ => None,
        };
        let clip = q.map(|q| self.session.identity.pool[q]);
        let speed = clip.map(|c| self.renderer.pacing(c.len as usize).1);
        json!({
            "annotator": annotator,
            // Every label wanted is given (query is null also when the open pairs are all shown
            // to others or skipped by this annotator).
            "done": self.session.done(),
            "query": q,
            "clips": q.map(|q| [0, 1].map(|side| format!("/clip/{q}/{side}.gif?token={}", self.token))),
            "starts": clip.map(|c| [c.first, c.second]),
            "len": clip.map(|c| c.len),
            "speed": speed,
            "returns": returns.map(|(a, b)| [a, b]),
            "returns_from": returns_from,
            "disagreement": disagreement,
            "labelled": self.session.labelled(),
            "target": self.session.identity.target,
            "mine": self.session.labelled_by(annotator),
            "answers": self.session.answers().len(),
            "can_undo": self.session.can_undo(annotator),
            "rule": match self.session.identity.rule {
                QueryRule::Uniform => "uniform",
                QueryRule::Disagreement => "ensemble disagreement",
            },
            "from_observations": self.renderer.replays_observations(),
        })
    }

    fn answer(&mut self, annotator: &str, body: &[u8]) -> Result<Reply, Reply> {
        let body: AnswerBody = serde_json::from_slice(body).map_err(|e| {
            Reply::error(
                400,
                format!("the body: expected {{\"query\": N, \"choice\": \"first\"|\"second\"|\"equal\"|\"skip\"}} ({e})"),
            )
        })?;
        let choice = Choice::parse(&body.choice).ok_or_else(|| {
            Reply::error(
                400,
                format!(
                    "choice \"{}\": expected first, second, equal or skip",
                    body.choice
                ),
            )
        })?;
        self.session
            .answer(
                annotator,
                body.query,
                choice,
                rfc3339_utc(std::time::SystemTime::now()),
            )
            .map_err(|e| Reply::error(409, e.to_string()))?;
        if let Err(e) = self.save() {
            // Not kept in memory either: the page shows the pair again.
            let _ = self.session.undo(annotator);
            return Err(Reply::error(
                500,
                format!("the answer could not be saved: {e:#}"),
            ));
        }
        self.maybe_refit();
        Ok(Reply::json(200, self.state(annotator)))
    }

    fn undo(&mut self, annotator: &str) -> Result<Reply, Reply> {
        self.session
            .undo(annotator)
            .map_err(|e| Reply::error(409, e.to_string()))?;
        self.save()
            .map_err(|e| Reply::error(500, format!("the undo could not be saved: {e:#}")))?;
        Ok(Reply::json(200, self.state(annotator)))
    }

    /// `N/0.gif` or `N/1.gif` of a pair N of the pool; anything else is no clip.
    fn clip(&mut self, rest: &str) -> Result<Reply, Reply> {
        let none = || Reply::error(404, format!("/clip/{rest}: no such clip"));
        let (q, side) = rest.split_once('/').ok_or_else(none)?;
        let side = match side {
            "0.gif" => 0,
            "1.gif" => 1,
            _ => return Err(none()),
        };
        if q.is_empty() || !q.bytes().all(|b| b.is_ascii_digit()) {
            return Err(none());
        }
        let query = q
            .parse::<usize>()
            .ok()
            .and_then(|q| self.session.identity.pool.get(q).copied())
            .ok_or_else(none)?;
        let start = if side == 0 { query.first } else { query.second } as usize;
        let gif = self
            .renderer
            .gif(&self.data, start, query.len as usize)
            .map_err(|e| Reply::error(500, format!("the clip could not be rendered: {e:#}")))?;
        Ok(Reply {
            status: 200,
            content_type: "image/gif",
            body: gif.to_vec(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_compare_whole_and_parameters_split() {
        assert!(same_token("abc", "abc"));
        assert!(!same_token("abd", "abc"));
        assert!(!same_token("ab", "abc"));
        assert!(!same_token("", "abc"));
        let p = params("token=t&annotator=al&x");
        assert_eq!((p["token"], p["annotator"], p.get("x")), ("t", "al", None));
    }
}
