#![no_main]
//! libFuzzer runner of the `dsec` target (the body is in ../fuzzing).

libfuzzer_sys::fuzz_target!(|data: &[u8]| evrecon_fuzzing::run(evrecon_fuzzing::target("dsec").unwrap(), data));
