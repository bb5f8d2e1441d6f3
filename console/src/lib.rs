//! DreamFly operator console: the axum server and the web UI.
//!
//! Empty until the console issue lands; it depends on `dreamfly-proto` only, and will stay so.
