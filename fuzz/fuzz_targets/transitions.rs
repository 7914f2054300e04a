//! Fuzzes the packed-transition decoder: what it accepts is valid and re-packs to the same bytes.
#![no_main]

use libfuzzer_sys::fuzz_target;
use shared::transition::Transition;

fuzz_target!(|data: &[u8]| {
    let mut out = Vec::new();
    if Transition::unpack_all(data, &mut out).is_ok() {
        let mut again = Vec::new();
        for (i, t) in out.iter().enumerate() {
            assert!(t.check(i).is_ok());
            t.pack_into(&mut again);
        }
        assert_eq!(again, data);
    }
});
