#![no_main]
//! libFuzzer runner of the `mesh_glb` target (the body is in ../fuzzing).

libfuzzer_sys::fuzz_target!(|data: &[u8]| evrecon_fuzzing::run(evrecon_fuzzing::target("mesh_glb").unwrap(), data));
