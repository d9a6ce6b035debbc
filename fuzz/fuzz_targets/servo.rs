//! cargo fuzz target: see `usv_vision::fuzz::servo`.
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| usv_vision::fuzz::servo(data));
