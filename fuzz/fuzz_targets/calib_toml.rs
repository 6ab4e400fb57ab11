#![no_main]
//! libFuzzer runner of the `calib_toml` target (the body is in ../fuzzing).

libfuzzer_sys::fuzz_target!(|data: &[u8]| evrecon_fuzzing::run(evrecon_fuzzing::target("calib_toml").unwrap(), data));
