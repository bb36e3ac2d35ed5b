"""Shared test setup.

Note: ``DRAKE_ALLOW_NETWORK=none`` cannot be set for the suite: with it, Drake 1.51's default
``PackageMap()`` (built by every ``Parser``) refuses to register its remote ``drake_models``
package and throws. Our models never refer to ``package://`` (test_panda_model checks it), so
nothing is fetched either way.
"""
