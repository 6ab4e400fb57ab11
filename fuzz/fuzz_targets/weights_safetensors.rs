#![no_main]
//! libFuzzer runner of the `weights_safetensors` target (the body is in ../fuzzing).

libfuzzer_sys::fuzz_target!(|data: &[u8]| evrecon_fuzzing::run(evrecon_fuzzing::target("weights_safetensors").unwrap(), data));
