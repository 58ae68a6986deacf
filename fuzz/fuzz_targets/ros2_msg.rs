#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| lelan_fuzz::ros2_msg(data));
