//! Shared helpers of the end-to-end tests (a test server on port 0, registries built in code).
