//! Operator authentication: a token from `config/console.toml` logs in and gets a session
//! cookie; every API route but login needs the cookie or the token as a bearer header.
//!
//! Sessions live in memory (a console restart logs everyone out, which is the safe failure).
//! Token comparison runs in constant time so the response time tells nothing about a prefix.

use crate::config::OperatorConfig;
use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Name of the session cookie a login sets.
pub const COOKIE: &str = "df_session";

/// Who is asking: an operator the config names, proven by token or session.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Operator {
    /// The configured name, stamped on every command this operator sends.
    pub name: String,
}

/// Why a request is not an operator's. `Missing` and `Rejected` are 401s; `Random` is the
/// server's failure, a 500.
#[derive(Debug, thiserror::Error)]
pub enum AuthError {
    /// Neither a bearer header nor the session cookie.
    #[error("no credentials")]
    Missing,
    /// A token no operator has, a malformed `Authorization` header, or an unknown or expired
    /// session. One variant for all, so a client learns nothing about which.
    #[error("unknown or expired credentials")]
    Rejected,
    /// The OS random source failed while making a session id.
    #[error("cannot make a session id: {0}")]
    Random(#[from] getrandom::Error),
}

/// The configured operators and the open sessions. A std `Mutex` guards the sessions: it is
/// held for a map lookup only, never across an await.
pub struct Auth {
    operators: Vec<OperatorConfig>,
    ttl: Duration,
    sessions: Mutex<HashMap<String, (Operator, Instant)>>,
}

fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl Auth {
    /// Sessions opened by [`Auth::login`] last `ttl`.
    pub fn new(operators: Vec<OperatorConfig>, ttl: Duration) -> Self {
        Auth { operators, ttl, sessions: Mutex::new(HashMap::new()) }
    }

    /// The operator whose token this is. Every configured token is compared, whatever matches.
    pub fn by_token(&self, token: &str) -> Result<Operator, AuthError> {
        let mut found = None;
        for o in &self.operators {
            if same(o.token.as_bytes(), token.as_bytes()) {
                found = Some(Operator { name: o.name.clone() });
            }
        }
        found.ok_or(AuthError::Rejected)
    }

    /// Checks the token and opens a session; returns the session id for the cookie.
    pub fn login(&self, token: &str) -> Result<(Operator, String), AuthError> {
        let op = self.by_token(token)?;
        let mut b = [0u8; 32];
        getrandom::fill(&mut b)?;
        let id: String = b.iter().map(|x| format!("{x:02x}")).collect();
        let mut s = self.sessions.lock().unwrap_or_else(|p| p.into_inner());
        let now = Instant::now();
        s.retain(|_, (_, exp)| *exp > now);
        s.insert(id.clone(), (op.clone(), now + self.ttl));
        Ok((op, id))
    }

    /// Ends a session; an unknown id is not an error (logging out twice is fine).
    pub fn logout(&self, session: &str) {
        self.sessions.lock().unwrap_or_else(|p| p.into_inner()).remove(session);
    }

    /// The operator of a live session; [`AuthError::Rejected`] if unknown or expired.
    pub fn by_session(&self, session: &str) -> Result<Operator, AuthError> {
        let s = self.sessions.lock().unwrap_or_else(|p| p.into_inner());
        match s.get(session) {
            Some((op, exp)) if *exp > Instant::now() => Ok(op.clone()),
            _ => Err(AuthError::Rejected),
        }
    }

    /// From request headers: `Authorization: Bearer <token>` or the session cookie.
    pub fn from_headers(&self, headers: &axum::http::HeaderMap) -> Result<Operator, AuthError> {
        if let Some(v) = headers.get(axum::http::header::AUTHORIZATION) {
            let token = v.to_str().ok().and_then(|v| v.strip_prefix("Bearer ")).ok_or(AuthError::Rejected)?;
            return self.by_token(token.trim());
        }
        match session_cookie(headers) {
            Some(id) => self.by_session(&id),
            None => Err(AuthError::Missing),
        }
    }
}

/// The value of our cookie in the `Cookie` headers, if any.
pub fn session_cookie(headers: &axum::http::HeaderMap) -> Option<String> {
    headers
        .get_all(axum::http::header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == COOKIE)
        .map(|(_, v)| v.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::{HeaderMap, HeaderValue, header};

    fn auth(ttl: Duration) -> Auth {
        Auth::new(
            vec![
                OperatorConfig { name: "alice".into(), token: "a".repeat(24) },
                OperatorConfig { name: "bob".into(), token: "b".repeat(24) },
            ],
            ttl,
        )
    }

    #[test]
    fn tokens_and_sessions() {
        let a = auth(Duration::from_secs(60));
        assert_eq!(a.by_token(&"b".repeat(24)).unwrap().name, "bob");
        assert!(a.by_token(&"b".repeat(23)).is_err() && a.by_token("").is_err());
        let (op, id) = a.login(&"a".repeat(24)).unwrap();
        assert_eq!(a.by_session(&id).unwrap(), op);
        let mut h = HeaderMap::new();
        h.insert(header::COOKIE, HeaderValue::from_str(&format!("x=1; {COOKIE}={id}")).unwrap());
        assert_eq!(a.from_headers(&h).unwrap().name, "alice");
        a.logout(&id);
        assert!(a.from_headers(&h).is_err());
        assert!(matches!(a.from_headers(&HeaderMap::new()), Err(AuthError::Missing)));
        let mut h = HeaderMap::new();
        h.insert(header::AUTHORIZATION, HeaderValue::from_static("Basic abc"));
        assert!(a.from_headers(&h).is_err());
    }

    #[test]
    fn sessions_expire() {
        let a = auth(Duration::ZERO);
        let (_, id) = a.login(&"a".repeat(24)).unwrap();
        assert!(a.by_session(&id).is_err());
    }
}
