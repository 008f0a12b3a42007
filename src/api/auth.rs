//! Bearer-token checks: writes need the token whenever one is configured; reads too when
//! `server.auth_read` is on (all but `/healthz`, which load balancers and container health
//! checks call without credentials). Both run before the body is read, so an
//! unauthenticated upload is refused without being buffered.

use axum::extract::{Request, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use subtle::ConstantTimeEq;

use super::error::ApiError;
use super::Shared;

/// Whether `given` equals `token`, in time independent of where they differ (`subtle`; the
/// lengths may show, which reveals only the token's length).
pub fn token_matches(given: &[u8], token: &[u8]) -> bool {
    given.ct_eq(token).into()
}

/// The credentials of `Authorization: Bearer <token>` (the scheme is case-insensitive,
/// RFC 9110 §11.1).
fn bearer(headers: &HeaderMap) -> Option<&str> {
    let v = headers.get(header::AUTHORIZATION)?.to_str().ok()?.trim();
    let (scheme, rest) = v.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| rest.trim())
}

/// `None` when the request carries `token`, else the 401 to answer (400 for a request with
/// several `Authorization` headers: the field is a singleton, and which one a proxy or a
/// server reads differs, so none of them is trusted).
fn check(headers: &HeaderMap, token: &str, what: &str) -> Option<Response> {
    if headers.get_all(header::AUTHORIZATION).iter().count() > 1 {
        return Some(
            ApiError::new(
                StatusCode::BAD_REQUEST,
                "ambiguous_authorization",
                "the request carries several Authorization headers; send exactly one `Authorization: Bearer <token>`",
            )
            .into_response(),
        );
    }
    let message = match bearer(headers) {
        None => format!("{what} needs `Authorization: Bearer <token>` (the token the service was started with, e.g. URVC_TOKEN)"),
        Some(g) if !token_matches(g.as_bytes(), token.as_bytes()) => {
            "the bearer token is wrong".to_string()
        }
        Some(_) => return None,
    };
    let mut r = ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", message).into_response();
    r.headers_mut()
        .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
    Some(r)
}

/// Writes need the token when one is configured.
pub async fn require_write_token(State(s): Shared, req: Request, next: Next) -> Response {
    if let Some(token) = &s.token {
        if let Some(refusal) = check(req.headers(), token, "this write") {
            return refusal;
        }
    }
    next.run(req).await
}

/// With `server.auth_read`, reads need the token too, except `/healthz`.
pub async fn require_read_token(State(s): Shared, req: Request, next: Next) -> Response {
    if let (true, Some(token)) = (s.auth_read, &s.token) {
        if req.uri().path() != "/healthz" {
            if let Some(refusal) = check(req.headers(), token, "this read (server.auth_read is on)")
            {
                return refusal;
            }
        }
    }
    next.run(req).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn token_matches_only_the_same_bytes() {
        assert!(token_matches(b"s3cret", b"s3cret"));
        assert!(!token_matches(b"s3cres", b"s3cret"));
        assert!(!token_matches(b"s3cre", b"s3cret"));
        assert!(!token_matches(b"", b"s3cret"));
    }

    #[test]
    fn bearer_scheme_is_case_insensitive() {
        let mut h = HeaderMap::new();
        h.insert(
            header::AUTHORIZATION,
            HeaderValue::from_static("bearer  abc "),
        );
        assert_eq!(bearer(&h), Some("abc"));
        h.insert(header::AUTHORIZATION, HeaderValue::from_static("Basic abc"));
        assert_eq!(bearer(&h), None);
        h.insert(header::AUTHORIZATION, HeaderValue::from_static("Bearer"));
        assert_eq!(bearer(&h), None);
    }
}
