//! SUMO's signal states as the wire's `SIGNAL_*` codes: one letter per link of a traffic light
//! (`getRedYellowGreenState`), one code per signal slot of the map.

use hilo_wire::{
    SIGNAL_GREEN, SIGNAL_GREEN_MINOR, SIGNAL_NONE, SIGNAL_OFF, SIGNAL_RED, SIGNAL_YELLOW,
};

/// The `SIGNAL_*` code of one SUMO signal state letter: `r` red, `s` stop sign and `u`
/// red-amber as red, `y` amber, `G` green with priority, `g` green without, `o`/`O` off or
/// blinking; anything else as no signal.
pub fn code(letter: u8) -> u8 {
    match letter {
        b'r' | b's' | b'u' => SIGNAL_RED,
        b'y' => SIGNAL_YELLOW,
        b'G' => SIGNAL_GREEN,
        b'g' => SIGNAL_GREEN_MINOR,
        b'o' | b'O' => SIGNAL_OFF,
        _ => SIGNAL_NONE,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sumo_signal_letters_map_to_codes() {
        assert_eq!(code(b'r'), SIGNAL_RED);
        assert_eq!(code(b's'), SIGNAL_RED);
        assert_eq!(code(b'G'), SIGNAL_GREEN);
        assert_eq!(code(b'g'), SIGNAL_GREEN_MINOR);
        assert_eq!(code(b'y'), SIGNAL_YELLOW);
        assert_eq!(code(b'O'), SIGNAL_OFF);
        assert_eq!(code(b'?'), SIGNAL_NONE);
    }
}
