#![no_main]
//! libFuzzer runner of the `nmnist` target (the body is in ../fuzzing).

libfuzzer_sys::fuzz_target!(|data: &[u8]| evrecon_fuzzing::run(evrecon_fuzzing::target("nmnist").unwrap(), data));
