//! Training configurations (TOML) and checkpoint state files (JSON): any text gives a
//! validated configuration or an error naming the file, never a panic; accepted configurations
//! round-trip through TOML.
#![no_main]

use std::path::Path;

use hyperpose_model::checkpoint::CheckpointState;
use hyperpose_model::TrainConfig;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    match TrainConfig::from_toml(text, Path::new("fuzz.toml")) {
        Ok(cfg) => {
            // Effective configurations are written to run folders and read back on resume.
            let back = TrainConfig::from_toml(&cfg.to_toml(), Path::new("again.toml")).expect("round trip");
            // Compared as text: a float field may hold NaN, which is never equal to itself.
            assert_eq!(back.to_toml(), cfg.to_toml());
            let _ = cfg.lr_at(cfg.iterations / 2);
        }
        Err(e) => assert!(e.to_string().contains("fuzz.toml"), "{e}"),
    }
    if let Ok(state) = serde_json::from_str::<CheckpointState>(text) {
        let _ = state.config.validate(Path::new("state.json"));
    }
});
