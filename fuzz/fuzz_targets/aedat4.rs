#![no_main]
//! libFuzzer runner of the `aedat4` target (the body is in ../fuzzing).

libfuzzer_sys::fuzz_target!(|data: &[u8]| evrecon_fuzzing::run(evrecon_fuzzing::target("aedat4").unwrap(), data));
