"""The toy sample stage planned over the whole dataset at once (no ``PLAN_PER_SEQUENCE``, as
a stage that decides something across drives, like stack's splits): the engine plans it
after every sequence's upstream stages, from the upstream items it kept."""

from tests.toy_stages.sample import NAME, OUTPUT_EXT, SPLITS, UPSTREAM, Params, plan, run, validate  # noqa: F401
