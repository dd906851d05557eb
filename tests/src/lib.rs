//! Integration tests that spawn the real binaries live in tests/tests/.
