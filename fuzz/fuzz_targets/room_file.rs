//! Fuzzes the `.room` parser: any bytes give a room that round-trips, or an error.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(room) = shared::room_file::parse(text, "fuzz.room") {
        let again = shared::room_file::to_text(&room, &[]);
        assert_eq!(
            shared::room_file::parse(&again, "again.room").unwrap(),
            room
        );
    }
});
