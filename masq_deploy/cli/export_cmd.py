"""``masq-deploy export`` and ``masq-deploy inspect``."""
