from pipeline.app import _hydra_main

if __name__ == "__main__":
    _hydra_main()
