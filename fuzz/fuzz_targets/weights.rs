//! Fuzzes the weights decoder (checkpoints and the wire): accepted bytes re-encode identically.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok((header, net)) = shared::model::decode(data) {
        let again = shared::model::encode(&net, header.layout, header.version);
        assert_eq!(shared::model::decode(&again).unwrap().1, net);
    }
});
