//! libFuzzer target: [`hiprehab_fuzz::serial_decoder`] (its properties: src/checks.rs).
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| hiprehab_fuzz::serial_decoder(data));
