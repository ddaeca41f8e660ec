//! The `lanet` command line: one binary, one subcommand per job.

mod cli;

use clap::Parser;

// The forward pass allocates and frees many short-lived tensors; mimalloc avoids the page-fault storm of
// the system allocator (FIELD_NOTES: 1.5–2.5 × faster forward+backward).
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    let args = cli::Cli::parse();
    match cli::run(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // `lanet inspect … | head` closing the pipe early is not an error worth a message.
        Err(err)
            if err.chain().any(|e| {
                e.downcast_ref::<std::io::Error>()
                    .is_some_and(|e| e.kind() == std::io::ErrorKind::BrokenPipe)
            }) =>
        {
            std::process::ExitCode::SUCCESS
        }
        Err(err) => {
            eprintln!("error: {err:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
