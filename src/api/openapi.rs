//! The OpenAPI 3.1 document of the HTTP API, hand-written (`openapi.json`) and compiled in,
//! so clients can be generated without a code generator in the server's build.
//! `tests/hardening.rs` checks that its paths and methods are exactly the router's.

use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};

/// The document, as served.
pub const DOCUMENT: &str = include_str!("openapi.json");

/// `GET /v1/openapi.json`.
pub async fn document() -> Response {
    (
        [(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/json"),
        )],
        DOCUMENT,
    )
        .into_response()
}
