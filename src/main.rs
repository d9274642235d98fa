fn main() -> std::process::ExitCode {
    volgrasp::cli::main()
}
