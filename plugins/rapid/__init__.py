"""The real robot link: the RAPID socket backend and a fake IRB120 controller (issue 9)."""
