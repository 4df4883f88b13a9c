//! The `omt-sim` binary: start-up only; the work is in the library.

fn main() -> std::process::ExitCode {
    omt_common::cli::main(omt_sim::cli::run)
}
