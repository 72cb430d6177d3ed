"""Views: plots, loop views, exports of the loop and the HTML report."""
