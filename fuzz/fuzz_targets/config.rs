//! Fuzzes the configuration loader: any text loads or gives a located error, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let _ = learner::config::parse_toml::<learner::train::TrainConfig>(text, "fuzz.toml");
});
