from .cli import run

if __name__ == "__main__":  # not when a worker process (``output.drawing``) imports the main module
    run()
