fn main() -> std::process::ExitCode {
    cubeqc::cli::main()
}
