"""The fuzz campaign over BuildScan's command line and core (run it with
``benchmarks/fuzz_campaign.py``): seed inputs, mutators, the case areas and the checks."""
