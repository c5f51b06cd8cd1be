//! libFuzzer target: [`hiprehab_fuzz::config_toml`] (its properties: src/checks.rs).
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| hiprehab_fuzz::config_toml(data));
