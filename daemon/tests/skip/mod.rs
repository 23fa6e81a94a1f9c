//! `skip_or_fail` for the daemon's integration tests: the same source file as
//! `tandem_tests::skip_or_fail` (tests/src/skip.rs), compiled in here, since these tests cannot
//! depend on tandem-tests (it depends on tandem-daemon; a dev-dependency back would build the
//! daemon twice).

#[path = "../../../tests/src/skip.rs"]
mod shared;

pub use shared::skip_or_fail;
