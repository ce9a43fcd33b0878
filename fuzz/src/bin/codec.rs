fn main() {
    afl::fuzz!(|data: &[u8]| cubeqc_fuzz::codec(data));
}
