#![no_main]
//! libFuzzer runner of the `depth_prior` target (the body is in ../fuzzing).

libfuzzer_sys::fuzz_target!(|data: &[u8]| evrecon_fuzzing::run(evrecon_fuzzing::target("depth_prior").unwrap(), data));
