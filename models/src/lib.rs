//! BooST models (placeholder until the first module lands).
