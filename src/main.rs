fn main() -> std::process::ExitCode {
    dmdflow::cli::main()
}
