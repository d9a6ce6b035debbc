//! cargo fuzz target: see `usv_vision::fuzz::letterbox`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| usv_vision::fuzz::letterbox(data));
