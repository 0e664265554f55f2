//! UR3 bridge (placeholder until the first module lands).
