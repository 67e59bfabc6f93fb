"""The reliability campaign's parts, one module each; ``bench/campaign.py`` runs them."""
