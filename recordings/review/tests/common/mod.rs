//! Reading a saved review back: the recording's chunks, as Rerun's own decoder gives them.

#![allow(clippy::unwrap_used, dead_code)] // tests may panic; each test uses part of it

use std::io::BufReader;
use std::path::Path;

use rerun::external::re_log_encoding::DecoderApp;
use rerun::log::{Chunk, LogMsg};

/// The recording's chunks of `entity` (temporal and static), in the order logged.
pub fn entity_chunks(path: &Path, entity: &str) -> Vec<Chunk> {
    let file = std::fs::File::open(path).unwrap();
    let mut out = Vec::new();
    for msg in DecoderApp::decode_lazy(BufReader::new(file)) {
        let LogMsg::ArrowMsg(store, arrow) = msg.unwrap() else {
            continue;
        };
        if store.kind() != rerun::StoreKind::Recording {
            continue;
        }
        let chunk = Chunk::from_arrow_msg(&arrow).unwrap();
        if chunk.entity_path().to_string() == format!("/{entity}") {
            out.push(chunk);
        }
    }
    out
}
