"""Reports: the HTML comparison and study reports, and the plots of runs."""
