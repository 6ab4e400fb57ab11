#![no_main]
//! libFuzzer runner of the `evt2` target (the body is in ../fuzzing).

libfuzzer_sys::fuzz_target!(|data: &[u8]| evrecon_fuzzing::run(evrecon_fuzzing::target("evt2").unwrap(), data));
