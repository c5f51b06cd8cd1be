//! libFuzzer target: [`hiprehab_fuzz::shm_validate`] (its properties: src/checks.rs).
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| hiprehab_fuzz::shm_validate(data));
